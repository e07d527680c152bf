"""Error pages: a short page for people, or JSON under ``/api/``, for every error the app answers with."""

from __future__ import annotations

from flask import Flask, render_template, request

from .api import json_response

TITLES = {400: "Please try again", 401: "Please sign in", 403: "Not available", 404: "Not found",
          405: "Not allowed", 409: "Could not save", 413: "Too much text", 422: "Please check your answer",
          500: "Something went wrong"}


def error_page(e):
    """Answer an HTTP error: its description in the page (never a 500's details), or as JSON under ``/api/``."""
    code = getattr(e, "code", 500) or 500
    if request.path.startswith("/api/"):
        return json_response({"error": getattr(e, "description", "error"), "status": code}, code)
    desc = getattr(e, "description", None) if code != 500 else None
    if code == 413:
        desc = "What you sent is too large. Please shorten your text."
    return render_template("worker/message.html", title=TITLES.get(code, "Error"), message=desc or
                           "Please go back and try again.", status=code), code


def register_error_pages(app: Flask) -> None:
    """Answer every status in ``TITLES`` with ``error_page``."""
    for code in TITLES:
        app.register_error_handler(code, error_page)
