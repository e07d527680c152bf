"""Text cleanup and spelling correction for crowd descriptions.

Two correctors share one interface, ``corrector.correct(text) -> (text, corrections)``:

* :class:`LanguageToolCorrector` talks to a LanguageTool server through
  ``language_tool_python`` (the paper's choice, section 3.2.2): a remote one at
  ``LANGUAGETOOL_URL``, or the library's local server where Java and a
  LanguageTool download are already present (we never trigger a download).
  Only spelling matches (issue type ``misspelling``) are applied, first
  suggestion, so grammar rules never rewrite a worker's wording.
* :class:`SymSpellCorrector` is the offline stand-in: ``symspellpy`` with the
  English frequency dictionary it ships, edit distance <= 2.

Both leave a protected vocabulary alone (the region's street, POI, brand and
building names), so "Starbucks" or "Kiasma" is never "corrected", and both
return every change as a record ``{start, end, before, after, rule, source}``
with offsets into the text they were given.
"""

from __future__ import annotations

import functools
import importlib.resources
import logging
import os
import re
import shutil
import unicodedata
from dataclasses import dataclass
from typing import Iterable, Protocol

from core.errors import ConfigError

log = logging.getLogger(__name__)

#: Zero-width and invisible formatting characters that carry no text.
ZERO_WIDTH = {"\u200b", "\u200c", "\u200d", "\u2060", "\ufeff", "\u00ad", "\u180e"}
REPLACEMENT_CHAR = "\ufffd"

#: Word tokens: letters/digits with inner apostrophes or hyphens ("don't", "two-way").
WORD_RE = re.compile(r"\w+(?:['\u2019-]\w+)*", re.UNICODE)

#: Words a navigation description is made of. When two dictionary words are
#: equally close to a typo, the one from this list wins ("trun" -> "turn", not "run").
NAVIGATION_LEXICON = frozenset(
    """
    turn left right straight ahead forward go walk continue until past pass along
    cross intersection junction crossing corner street road avenue block building
    store shop restaurant cafe church park tree trees traffic light lights sign
    side front behind opposite across next near towards toward reach reaching stop
    destination meters metres around slight slightly keep follow first second third
    red blue green yellow white black brown grey gray orange tall small large big
    glass brick entrance door window tower bridge square statue fountain bus stop
    """.split()
)


def clean_text(text: str | None) -> tuple[str, list[dict]]:
    """Return ``text`` as printable NFC text with single spaces, and what was removed.

    Removed: control characters (newlines and tabs become spaces), U+FFFD
    replacement characters, zero-width and other invisible format characters,
    surrogates and unassigned or private-use code points. Every kind of removal
    is reported as ``{"kind": ..., "char": "U+XXXX", "count": n}``.
    """
    if text is None:
        return "", []
    removed: dict[tuple[str, str], int] = {}
    out = []
    for ch in unicodedata.normalize("NFC", str(text)):
        cat = unicodedata.category(ch)
        if ch in "\t\n\r\v\f" or cat in {"Zs", "Zl", "Zp"}:
            out.append(" ")
            continue
        if ch == REPLACEMENT_CHAR:
            kind = "replacement"
        elif ch in ZERO_WIDTH or cat == "Cf":
            kind = "zero-width" if ch in ZERO_WIDTH else "format"
        elif cat == "Cc":
            kind = "control"
        elif cat in {"Cs", "Co", "Cn"}:
            kind = "unassigned"
        else:
            out.append(ch)
            continue
        key = (kind, f"U+{ord(ch):04X}")
        removed[key] = removed.get(key, 0) + 1
    # NFC again: dropping a character can bring a base letter and a combining mark together.
    cleaned = unicodedata.normalize("NFC", re.sub(r" {2,}", " ", "".join(out)).strip())
    return cleaned, [{"kind": k, "char": c, "count": n} for (k, c), n in sorted(removed.items())]


def words(text: str) -> list[str]:
    """Return the word tokens of ``text``."""
    return WORD_RE.findall(text)


def protected_vocabulary(names: Iterable[str | None]) -> frozenset[str]:
    """Return the lower-cased word tokens of ``names`` (street, POI, brand, building names)."""
    vocab = set()
    for name in names:
        if not name or not isinstance(name, str):
            continue
        for w in words(unicodedata.normalize("NFC", name)):
            vocab.add(w.lower())
    return frozenset(vocab)


class Corrector(Protocol):
    name: str

    def correct(self, text: str) -> tuple[str, list[dict]]: ...


def apply_edits(text: str, edits: list[dict]) -> str:
    """Apply non-overlapping ``{start, end, after}`` edits (offsets into ``text``)."""
    out, pos = [], 0
    for e in sorted(edits, key=lambda e: e["start"]):
        if e["start"] < pos:
            continue
        out.append(text[pos : e["start"]])
        out.append(e["after"])
        pos = e["end"]
    out.append(text[pos:])
    return "".join(out)


def _match_case(template: str, word: str) -> str:
    if template.isupper() and len(template) > 1:
        return word.upper()
    if template[:1].isupper():
        return word[:1].upper() + word[1:]
    return word


@functools.lru_cache(maxsize=1)
def _symspell(max_edit_distance: int):
    from symspellpy import SymSpell

    sym = SymSpell(max_dictionary_edit_distance=max_edit_distance, prefix_length=7)
    path = importlib.resources.files("symspellpy") / "frequency_dictionary_en_82_765.txt"
    if not sym.load_dictionary(str(path), term_index=0, count_index=1, encoding="utf-8"):
        msg = f"symspellpy's bundled dictionary {str(path)!r} could not be read; reinstall symspellpy."
        raise RuntimeError(msg)
    return sym


@dataclass
class SymSpellCorrector:
    """Offline word-by-word spelling correction with symspellpy's bundled English dictionary.

    A word is left alone when it is in the dictionary or the protected
    vocabulary, is shorter than ``min_length``, holds a digit, is all capitals
    (an acronym), or is capitalised inside a sentence (most likely a name the
    OSM data does not know).
    """

    protected: frozenset[str] = frozenset()
    max_edit_distance: int = 2
    min_length: int = 3
    name: str = "offline-symspell"

    def __post_init__(self):
        self._sym = _symspell(self.max_edit_distance)
        self._cache: dict[str, str | None] = {}

    def _suggest(self, lower: str) -> tuple[str, int] | None:
        from symspellpy import Verbosity

        max_d = 1 if len(lower) <= 4 else self.max_edit_distance
        found = self._sym.lookup(lower, Verbosity.CLOSEST, max_edit_distance=max_d)
        if not found or found[0].distance == 0:
            return None
        best = [s for s in found if s.distance == found[0].distance]
        domain = [s for s in best if s.term in NAVIGATION_LEXICON]
        pick = (domain or best)[0]
        return pick.term, pick.distance

    def correct(self, text: str) -> tuple[str, list[dict]]:
        edits = []
        words_ = self._sym.words
        for m in WORD_RE.finditer(text):
            w = m.group(0)
            lower = w.lower()
            if (
                len(w) < self.min_length
                or lower in self.protected
                or lower in words_
                or any(c.isdigit() for c in w)
                or (w.isupper() and len(w) > 1)
                or "_" in w
            ):
                continue
            if w[:1].isupper() and not _sentence_start(text, m.start()):
                continue
            if any(part in self.protected for part in re.split(r"['\u2019-]", lower)):
                continue
            if lower not in self._cache:
                self._cache[lower] = self._suggest(lower)
            hit = self._cache[lower]
            if hit is None:
                continue
            term, dist = hit
            edits.append(
                {
                    "start": m.start(),
                    "end": m.end(),
                    "before": w,
                    "after": _match_case(w, term),
                    "rule": f"SYMSPELL_EDIT_DISTANCE_{dist}",
                    "source": self.name,
                }
            )
        return apply_edits(text, edits), edits


def _sentence_start(text: str, pos: int) -> bool:
    before = text[:pos].rstrip()
    return not before or before[-1] in ".!?:;\"'(\u201c"


class LanguageToolCorrector:
    """Spelling correction through a LanguageTool server (remote or local)."""

    name = "languagetool"

    def __init__(self, protected: frozenset[str] = frozenset(), *, url: str | None = None, language: str = "en-US"):
        import language_tool_python

        self.protected = protected
        self.url = url
        self._tool = language_tool_python.LanguageTool(language, remote_server=url) if url else (
            language_tool_python.LanguageTool(language)
        )

    def close(self) -> None:
        self._tool.close()

    def correct(self, text: str) -> tuple[str, list[dict]]:
        if not text:
            return text, []
        edits = []
        for m in self._tool.check(text):
            if getattr(m, "rule_issue_type", "") != "misspelling" or not m.replacements:
                continue
            start, end = m.offset, m.offset + m.error_length
            before = text[start:end]
            if before.lower() in self.protected or any(w.lower() in self.protected for w in words(before)):
                continue
            edits.append(
                {
                    "start": start,
                    "end": end,
                    "before": before,
                    "after": m.replacements[0],
                    "rule": m.rule_id,
                    "source": self.name,
                }
            )
        return apply_edits(text, edits), edits


def _local_languagetool_available() -> bool:
    if shutil.which("java") is None:
        return False
    try:
        from language_tool_python.utils import find_existing_language_tool_downloads, get_language_tool_download_path

        return bool(find_existing_language_tool_downloads(get_language_tool_download_path()))
    except Exception:  # noqa: BLE001 - any failure here just means "not available"
        return False


def make_corrector(protected: frozenset[str], *, mode: str = "auto", url: str | None = None) -> tuple[Corrector, str]:
    """Pick a corrector: LanguageTool when reachable, else the offline one.

    ``mode`` is ``auto``, ``languagetool`` or ``offline``. ``url`` defaults to
    ``$LANGUAGETOOL_URL``. Returns the corrector and a sentence saying why it was chosen.
    """
    if mode not in {"auto", "languagetool", "offline"}:
        msg = f"The spelling corrector must be auto, languagetool or offline, got {mode!r}."
        raise ConfigError(msg)
    url = url or os.environ.get("LANGUAGETOOL_URL") or None
    if mode != "offline":
        if url or _local_languagetool_available():
            try:
                corrector = LanguageToolCorrector(protected, url=url)
                where = url or "the local LanguageTool server"
                return corrector, f"LanguageTool at {where}"
            except Exception as e:  # noqa: BLE001 - unreachable server: fall back, and say so
                reason = f"LanguageTool at {url or 'the local server'} is unreachable ({type(e).__name__}: {e})"
                if mode == "languagetool":
                    msg = f"{reason}; set LANGUAGETOOL_URL to a running server or use --corrector offline."
                    raise ConfigError(msg) from e
                log.warning("%s; using the offline corrector.", reason)
                return SymSpellCorrector(protected), f"offline symspellpy ({reason})"
        if mode == "languagetool":
            msg = ("No LanguageTool server: set LANGUAGETOOL_URL, or install Java and LanguageTool, "
                   "or use --corrector offline.")
            raise ConfigError(msg)
        return SymSpellCorrector(protected), "offline symspellpy (no LANGUAGETOOL_URL and no local LanguageTool)"
    return SymSpellCorrector(protected), "offline symspellpy (requested)"
