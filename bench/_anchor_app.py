"""The load test's anchor: a bare Flask + SQLite-WAL app that renders a page and inserts one row per submit.

It does what the real app's ranking task does at its simplest, with none of the
checks: ``GET /task/<n>`` renders a small Jinja page with a form, ``POST /submit``
inserts one row and answers 303 to the next task. ``bench/load.py`` runs it under
gunicorn beside the real app, with the same client, so the two rates compare.

Run alone: ``ANCHOR_DB=/tmp/anchor.db gunicorn -w 4 -b 127.0.0.1:5100 bench._anchor_app:app``.
"""

from __future__ import annotations

import os
import sqlite3
import threading
import time

from flask import Flask, redirect, render_template_string, request

PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>Task {{ n }}</title></head>
<body>
<h1>Which is the better landmark?</h1>
<p>Task {{ n }} for {{ worker }}.</p>
<form method="post" action="/submit">
  <input type="hidden" name="n" value="{{ n }}">
  <input type="hidden" name="worker" value="{{ worker }}">
  {% for c in choices %}<label><input type="radio" name="choice" value="{{ c }}"> {{ c }}</label>{% endfor %}
  <button type="submit">Submit</button>
</form>
</body></html>
"""

app = Flask(__name__)
SCHEMA = ("CREATE TABLE IF NOT EXISTS submissions (id INTEGER PRIMARY KEY, worker TEXT NOT NULL, "
          "key TEXT NOT NULL UNIQUE, choice TEXT NOT NULL, created_at REAL NOT NULL)")


_local = threading.local()


def _db() -> sqlite3.Connection:
    """One connection per serving thread (a sync worker has one; a gthread worker several)."""
    conn = getattr(_local, "conn", None)
    if conn is None:
        conn = _local.conn = sqlite3.connect(os.environ["ANCHOR_DB"], timeout=10, isolation_level=None)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA busy_timeout=10000")
        conn.execute("PRAGMA synchronous=NORMAL")
    return conn


def init_db(path: str) -> None:
    conn = sqlite3.connect(path, isolation_level=None)
    conn.execute("PRAGMA journal_mode=WAL")
    conn.execute(SCHEMA)
    conn.close()


@app.get("/task/<int:n>")
def task(n: int):
    return render_template_string(PAGE, n=n, worker=request.args.get("worker", "w"), choices=("left", "right", "tie"))


@app.post("/submit")
def submit():
    f = request.form
    conn = _db()
    # INSERT OR IGNORE: a replayed submit keeps exactly one row (the key is the client's submission key).
    conn.execute("INSERT OR IGNORE INTO submissions (worker, key, choice, created_at) VALUES (?, ?, ?, ?)",
                 (f.get("worker", "w"), f.get("key", ""), f.get("choice", "tie"), time.time()))
    return redirect(f"/task/{int(f.get('n', 0)) + 1}", 303)


@app.get("/health")
def health():
    return {"status": "ok"}
