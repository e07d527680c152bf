"""Exception classes for the ranking package; each subclasses the pipeline's nearest one."""

from core.errors import ConfigError, InputFileError, Talk2NavError


class TooFewImagesError(Talk2NavError, ValueError):
    """The panos hold fewer admissible image pairs than were asked for."""


class NoJudgementsError(InputFileError):
    """There are no preference judgements to train on yet."""


class UnknownImagesError(InputFileError):
    """Judgements name images that no given panos index holds."""


class CheckpointError(Talk2NavError, ValueError):
    """A ranker checkpoint is missing, unreadable, or from a different config."""


class BackboneUnavailableError(ConfigError, ImportError):
    """An optional backbone (ResNet-101) needs an extra install or a weights file."""
