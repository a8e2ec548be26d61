"""Error hierarchy: bad input (exit 2) versus an internal bug (exit 1); reasons put on one line."""

from __future__ import annotations

from pathlib import Path


class PipelineError(Exception):
    """Base of every error the pipeline expects and reports in one line (never a traceback)."""


class InputError(PipelineError):
    """Bad input: a file, a config value or a command-line argument. The CLI exits with 2.

    The message reads ``<where>: <reason>`` so that a user sees at once which file is at fault.
    """

    def __init__(self, where: str | Path, reason: str):
        self.where = str(where)
        self.reason = reason
        super().__init__(f"{self.where}: {reason}")


class UsageError(InputError):
    """A wrong command line: unknown option, missing argument, no inputs found."""


class ConfigError(InputError):
    """A config file or ``--set`` override that does not fit the schema."""


class CaptureFormatError(InputError):
    """A capture file that cannot be parsed, or holds nothing we can use."""


class LandmarkError(InputError):
    """A capture lacks the shoulder/elbow/wrist/hand points that later stages need."""


class SubjectError(InputError):
    """A file whose subjects (``Subject:`` name prefixes) cannot be told apart, or that lacks the one asked for."""


class SchemaError(InputError):
    """A saved artefact (capture, model) with a missing or unsupported schema version."""


class SimulationDiverged(PipelineError):
    """The physics went non-finite or ran away; the capture is marked failed, the batch goes on."""


#: Most items :func:`listing` names before it says how many more there are.
MAX_LISTED = 12


def one_line(exc: BaseException | str, limit: int = 200) -> str:
    """``exc`` (an exception as ``Type: message``, or a text) on one line of at most ``limit`` characters."""
    text = exc if isinstance(exc, str) else (f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__)
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def listing(items: list[str]) -> str:
    """The first :data:`MAX_LISTED` of ``items`` joined by commas, and how many more there are."""
    shown = ", ".join(items[:MAX_LISTED])
    return shown + (f", ... ({len(items) - MAX_LISTED} more)" if len(items) > MAX_LISTED else "")
