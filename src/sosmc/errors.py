"""User-facing errors: each carries a one-line message naming the problem and the fix."""


class SosmcError(Exception):
    """Base class of every error sosmc reports to a user (CLI exit status 2)."""


class ConfigError(SosmcError, ValueError):
    """A vehicle, uncertainty or scenario description is malformed or out of range."""


class DivergenceError(SosmcError, RuntimeError):
    """A simulation left the model's validity (non-finite state or |theta| >= 89 deg)."""


def interrupted_in_callback(exc: BaseException) -> bool:
    """Whether ``exc`` is a Ctrl-C that landed inside a Python callback of a jitted computation (the compiled
    loop, called through ``jax.pure_callback``): JAX hands it on as a JaxRuntimeError or a ValueError whose text
    is the callback's traceback, ending in KeyboardInterrupt."""
    lines = [line for line in str(exc).splitlines() if line.strip()]
    return (isinstance(exc, (RuntimeError, ValueError)) and bool(lines) and "CpuCallback error" in lines[0]
            and lines[-1].startswith("KeyboardInterrupt"))


def out_of_memory(exc: BaseException) -> bool:
    """Whether ``exc`` says memory ran out: Python's MemoryError, or XLA's RESOURCE_EXHAUSTED / "out of memory"
    (a JaxRuntimeError)."""
    if isinstance(exc, MemoryError):
        return True
    text = str(exc)
    return type(exc).__name__ in ("JaxRuntimeError", "XlaRuntimeError") and (
        "RESOURCE_EXHAUSTED" in text or "out of memory" in text.lower())
