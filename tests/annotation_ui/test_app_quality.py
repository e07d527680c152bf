"""Street-name checks: the one combined pattern agrees with the pattern of every name."""

from __future__ import annotations

import random

import pytest

from annotation_ui import quality

NAMES = ["Testikatu", "Mannerheimintie", "Fifth Avenue", "Main Street", "St. John's Road", "Kaivokatu",
         "Pitkänsillanranta", "O'Connell Street", "Penkkikatu 1", "Penkkikatu 12"]
WORDS = ["walk", "Main", "St", "Street", "Fifth", "Ave", "Avenue", "kaivokatu", "KAIVOKATU.", "Testikatu's",
         "testikatu2", "_Testikatu", "st.", "John's", "Road", "O'Connell", "left", "Pitkänsillanranta",
         "pitkänsillanrantaa", "Penkkikatu", "1", "12", "123", "-", ".", "  ", "\n"]


def test_the_combined_pattern_finds_exactly_what_the_names_find():
    pats = quality.street_name_patterns(NAMES)
    one_by_one = list(pats)  # a plain list has no combined pattern
    rng = random.Random(7)
    for _ in range(5_000):
        text = " ".join(rng.choice(WORDS) for _ in range(rng.randint(1, 8)))
        if rng.random() < 0.3:
            text = text.replace(" ", rng.choice(["  ", "\t", "-", ""]), 1)
        assert quality.street_names_in(text, pats) == quality.street_names_in(text, one_by_one), text


@pytest.mark.parametrize("text, names", [
    ("Walk down Main St. to the corner", ["Main Street"]),
    ("Turn left at kaivokatu and then at Fifth Ave", ["Fifth Avenue", "Kaivokatu"]),
    ("Stop at the house on Penkkikatu 12", ["Penkkikatu 12"]),
    ("Stop at the tall yellow building", []),
    ("", []),
])
def test_street_names_are_found_whole_word_and_abbreviated(text, names):
    assert sorted(quality.street_names_in(text, quality.street_name_patterns(NAMES))) == names


def test_no_names_no_pattern():
    pats = quality.street_name_patterns(["abc", "  "])
    assert pats == [] and pats.any is None and quality.street_names_in("abc street", pats) == []
