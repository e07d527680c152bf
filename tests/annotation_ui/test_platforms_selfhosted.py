"""Self-hosted invite links: signed tokens, spoofing, expiry, completion, CLI."""

from __future__ import annotations

import time

import pytest
from itsdangerous import URLSafeTimedSerializer

from annotation_ui.platforms import Arrival, PlatformConfigError, PlatformError, get_platform, make_invite_token
from annotation_ui.platforms.__main__ import main as cli_main
from annotation_ui.platforms.selfhosted import INVITE_SALT, SelfHostedPlatform, read_invite_token

SECRET = "test-secret-key"
SETTINGS = {"SECRET_KEY": SECRET}


def test_valid_token_gives_the_worker():
    p = get_platform("selfhosted", SETTINGS)
    a = p.arrival({"token": make_invite_token("alice-01", SECRET, invite_id="inv-alice-1")})
    assert a == Arrival(platform="selfhosted", worker_id="alice-01", preview=False,
                        external_assignment_id=None, external_task_id=None, submit_to=None, invite_id="inv-alice-1")
    # Each token made without an id gets a new one, so each can be revoked on its own.
    ids = {p.arrival({"token": make_invite_token("alice-01", SECRET)}).invite_id for _ in range(3)}
    assert len(ids) == 3 and all(ids)


def _tamper(token: str) -> str:
    payload, rest = token.split(".", 1)
    forged = URLSafeTimedSerializer("x", salt="y").dumps({"w": "mallory"}).split(".", 1)[0]
    return forged + "." + rest


@pytest.mark.parametrize(
    "args, message",
    [
        ({}, "This page needs your invitation link. Please open the link you were sent."),
        ({"worker_id": "alice-01"},
         "This link names a worker without an invitation token. Please use the exact link you were sent."),
        ({"workerId": "alice-01"},
         "This link names a worker without an invitation token. Please use the exact link you were sent."),
        ({"token": "garbage"}, "This invitation link is not valid. Please use the exact link you were sent."),
        ({"token": make_invite_token("alice-01", "another-secret")},
         "This invitation link is not valid. Please use the exact link you were sent."),
        ({"token": URLSafeTimedSerializer(SECRET, salt="other-salt").dumps({"w": "alice"})},
         "This invitation link is not valid. Please use the exact link you were sent."),
        ({"token": URLSafeTimedSerializer(SECRET, salt=INVITE_SALT).dumps({"w": "<script>"})},
         "This invitation link is not valid. Please use the exact link you were sent."),
        ({"token": URLSafeTimedSerializer(SECRET, salt=INVITE_SALT).dumps(["alice"])},
         "This invitation link is not valid. Please use the exact link you were sent."),
        ({"token": "a" * 600}, "This invitation link is not valid. Please use the exact link you were sent."),
    ],
)
def test_bad_arrivals_are_refused(args, message):
    p = get_platform("selfhosted", SETTINGS)
    with pytest.raises(PlatformError) as e:
        p.arrival(args)
    assert str(e.value) == message


def test_tampered_payload_is_refused():
    token = make_invite_token("alice-01", SECRET)
    with pytest.raises(PlatformError, match="not valid"):
        get_platform("selfhosted", SETTINGS).arrival({"token": _tamper(token)})


def test_bare_worker_id_beside_a_valid_token_is_ignored():
    p = get_platform("selfhosted", SETTINGS)
    a = p.arrival({"token": make_invite_token("alice-01", SECRET), "worker_id": "mallory"})
    assert a.worker_id == "alice-01"


def test_token_expiry(monkeypatch):
    token = make_invite_token("bob", SECRET, max_age_s=60)
    assert read_invite_token(token, SECRET) == "bob"
    real = time.time
    monkeypatch.setattr(time, "time", lambda: real() + 3600)
    with pytest.raises(PlatformError,
                       match="^This invitation link has expired. Please ask the organisers for a new one.$"):
        read_invite_token(token, SECRET)


def test_settings_default_max_age_applies_to_tokens_without_one(monkeypatch):
    p = get_platform("selfhosted", {"SECRET_KEY": SECRET, "INVITE_MAX_AGE_S": "10"})
    token = make_invite_token("carol", SECRET)
    assert p.arrival({"token": token}).worker_id == "carol"
    real = time.time
    monkeypatch.setattr(time, "time", lambda: real() + 100)
    with pytest.raises(PlatformError, match="expired"):
        p.arrival({"token": token})


@pytest.mark.parametrize("worker", ["", "has space", "-leading", "x" * 65, "é"])
def test_bad_worker_ids_cannot_be_invited(worker):
    with pytest.raises(PlatformConfigError, match="is not valid"):
        make_invite_token(worker, SECRET)


def test_empty_secret_is_a_config_error():
    with pytest.raises(PlatformConfigError, match="SECRET_KEY is empty"):
        get_platform("selfhosted", {})


def test_completion_redirects_to_thanks():
    p = get_platform("selfhosted", {"SECRET_KEY": SECRET, "SELFHOSTED_THANKS_URL": "/thanks/{assignment}"})
    a = p.arrival({"token": make_invite_token("dave", SECRET)})
    assert p.completion(a, local_assignment_id="as-7", answer={}) == {"kind": "redirect", "url": "/thanks/as-7"}
    assert get_platform("selfhosted", SETTINGS).completion(a, local_assignment_id="x", answer={})["url"] == "/thanks"


def test_repr_hides_the_secret():
    assert SECRET not in repr(SelfHostedPlatform(SECRET))
    assert get_platform("selfhosted", SETTINGS).frame_ancestors == ("'self'",)


def test_unknown_platform():
    with pytest.raises(PlatformConfigError,
                       match="^Unknown crowd platform 'figure8'; choose one of selfhosted, prolific, mturk.$"):
        get_platform("figure8", SETTINGS)


def test_cli_prints_working_invite_links(monkeypatch, capsys):
    monkeypatch.setenv("SECRET_KEY", SECRET)
    assert cli_main(["invite", "--worker", "w1", "--worker", "w2", "--base-url", "http://127.0.0.1:5000/"]) == 0
    lines = capsys.readouterr().out.split()
    assert len(lines) == 2 and all(x.startswith("http://127.0.0.1:5000/?token=") for x in lines)
    p = get_platform("selfhosted", SETTINGS)
    assert [p.arrival({"token": x.split("token=", 1)[1]}).worker_id for x in lines] == ["w1", "w2"]


def test_cli_without_secret_fails_clearly(monkeypatch, capsys):
    monkeypatch.delenv("SECRET_KEY", raising=False)
    assert cli_main(["invite", "--worker", "w1"]) == 2
    assert "SECRET_KEY is empty" in capsys.readouterr().err
