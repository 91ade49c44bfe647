"""User-facing errors: each carries a one-line message naming the problem and the fix."""


class SosmcError(Exception):
    """Base class of every error sosmc reports to a user (CLI exit status 2)."""


class ConfigError(SosmcError, ValueError):
    """A vehicle, uncertainty or scenario description is malformed or out of range."""


class DivergenceError(SosmcError, RuntimeError):
    """A simulation left the model's validity (non-finite state or |theta| >= 89 deg)."""


def out_of_memory(exc: BaseException) -> bool:
    """Whether ``exc`` says memory ran out: Python's MemoryError, or XLA's RESOURCE_EXHAUSTED / "out of memory"
    (a JaxRuntimeError)."""
    if isinstance(exc, MemoryError):
        return True
    text = str(exc)
    return type(exc).__name__ in ("JaxRuntimeError", "XlaRuntimeError") and (
        "RESOURCE_EXHAUSTED" in text or "out of memory" in text.lower())
