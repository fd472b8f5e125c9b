"""The framework's exceptions (the tree is in :mod:`channel_models.errors`, declared
once in the bottom package so every layer can raise them)."""

from channel_models.errors import *  # noqa: F403
from channel_models.errors import __all__ as __all__
