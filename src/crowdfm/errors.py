"""Errors that crowdfm raises on bad input. Each message names the field, file or element and the value."""


class CrowdFMError(ValueError):
    """Base class: the CLI prints these as one clean line instead of a traceback."""


class ConfigError(CrowdFMError):
    """A configuration field has an impossible value."""


class ScenarioError(CrowdFMError):
    """A scenario file or world name is malformed, unknown or inconsistent."""


class CheckpointError(CrowdFMError):
    """A checkpoint does not match the model it is loaded into."""


class DataError(CrowdFMError):
    """A dataset file is malformed, truncated or corrupted."""


def check_finite(name: str, value) -> None:
    """Raise CrowdFMError naming `name` when `value` (array-like) holds NaN or inf."""
    import numpy as np

    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        bad = arr[~np.isfinite(arr)].ravel()[:3].tolist()
        raise CrowdFMError(f"{name} must be finite, got {bad} in {arr.ravel()[:8].tolist()}")


class ScenarioWarning(UserWarning):
    """A scenario file holds something crowdfm reads past (an unknown element): the message names it and its line."""
