"""The evaluator's and the environment's option values, importable without numba (for fast ``--help``)."""

#: Action directions: relative to the current heading (the paper), or absolute compass sectors.
MODES = ("relative", "absolute")
#: What an action does when no road lies in its sector: take the nearest road, or stay put.
NO_ROAD = ("nearest", "stay")
#: The trajectory budget over the ground truth (0.3 = 30% longer) and the success radius, metres.
DEFAULT_EXTRA = 0.3
DEFAULT_THRESHOLD_M = 100.0
#: Difficulty levels (landmarks per sub-route; "all" = every level) and the splits one can score.
LEVEL_KEYS = ("1", "2", "3", "4", "all")
SPLIT_CHOICES = ("train", "val", "test", "all")
