"""User-facing errors: each carries a one-line message naming the problem and the fix."""


class SosmcError(Exception):
    """Base class of every error sosmc reports to a user (CLI exit status 2)."""


class ConfigError(SosmcError, ValueError):
    """A vehicle, uncertainty or scenario description is malformed or out of range."""


class DivergenceError(SosmcError, RuntimeError):
    """A simulation left the model's validity (non-finite state or |theta| >= 89 deg)."""
