"""The errors a reward raises, one class per kind of failure.

Every class derives from :class:`RewardError` and carries:

- ``kind``: the engine's name of the failure (``"rejected"``, ``"compile"``, ``"trap"``, ...),
  the ``kind`` of the JSON that ``dycot reward check --json`` and the service print;
- ``line``: the 1-based snippet line it points at, or ``None``;
- ``message``: the text a person reads;
- ``details``: that JSON error object as a dict (for a compile error it holds every compiler
  diagnostic; for a trap or an invalid output, ``details["transition"]`` is the index in the
  batch where it is known).

Catch :class:`RewardError` for "the reward is not usable", or one subclass for one kind.
Errors of the caller (arrays of the wrong shape, an unknown option) are ``ValueError`` /
``TypeError`` as usual in Python.
"""

from __future__ import annotations

from typing import Any, Dict, Optional

__all__ = [
    "RewardError",
    "Rejected",
    "CompileError",
    "CompilerLimit",
    "CompilerCrash",
    "JailError",
    "AbiError",
    "Trap",
    "InvalidOutput",
    "ToolchainMissing",
    "DescriptorError",
    "HostIOError",
    "Misuse",
    "from_details",
]


class RewardError(Exception):
    """A reward snippet (or its env descriptor) cannot be used; see the subclasses."""

    kind: str
    line: Optional[int]
    message: str
    details: Dict[str, Any]

    def __init__(self, message: str, kind: str = "", line: Optional[int] = None, details: Optional[Dict[str, Any]] = None):
        super().__init__(message)
        self.message = message
        self.kind = kind
        self.line = line
        self.details = dict(details or {})

    def __reduce__(self):  # picklable across processes (vector envs in subprocesses)
        return (type(self), (self.message, self.kind, self.line, self.details))


class Rejected(RewardError):
    """The token scanner refused a construct before compiling (``unsafe``, ``std::fs``, ...)."""


class CompileError(RewardError):
    """The compiler refused the snippet; ``details["diagnostics"]`` lists its messages."""


class CompilerLimit(RewardError):
    """The compiler ran out of time or memory (a const-evaluation loop, a macro bomb)."""


class CompilerCrash(RewardError):
    """The compiler died from a signal, or left output that is not a plain module file."""


class JailError(RewardError):
    """The compiler jail cannot be set up, so nothing untrusted was compiled."""


class AbiError(RewardError):
    """The module does not follow the guest ABI."""


class Trap(RewardError):
    """The reward trapped while running: fuel, deadline, memory, stack or a guest panic.

    ``details["trap"]`` names the class (``fuel``, ``deadline``, ``memory``,
    ``stack_overflow``, ``panic``, ``unreachable``, ``out_of_bounds``, ``arithmetic``, ``other``). The reward stays usable: its instance is replaced and every env slot's
    ``State`` starts over.
    """


class InvalidOutput(RewardError):
    """The reward returned NaN, an infinity or a value beyond the output bound."""


class ToolchainMissing(RewardError):
    """A compiler (the wasm32 ``rustc`` or ``asc``) is missing; the message says how to install it."""


class DescriptorError(RewardError):
    """The env descriptor is not usable (names, texts, sizes or JSON)."""


class HostIOError(RewardError):
    """A host-side file operation failed (the scratch directory, the module cache)."""


class Misuse(RewardError):
    """The reward API was used wrongly (a batch over the limit, for instance)."""


_BY_KIND = {
    "rejected": Rejected,
    "compile": CompileError,
    "compiler_limit": CompilerLimit,
    "compiler_crash": CompilerCrash,
    "jail": JailError,
    "abi": AbiError,
    "trap": Trap,
    "invalid_output": InvalidOutput,
    "toolchain": ToolchainMissing,
    "descriptor": DescriptorError,
    "io": HostIOError,
    "misuse": Misuse,
}


def from_details(details: Dict[str, Any]) -> RewardError:
    """The exception for an error object as the CLI and the service print it (``kind``, ``message``, ...)."""
    kind = str(details.get("kind", ""))
    cls = _BY_KIND.get(kind, RewardError)
    line = details.get("line")
    if not isinstance(line, int):
        diags = details.get("diagnostics") or []
        line = next((d.get("line") for d in diags if isinstance(d, dict) and d.get("level") == "error"), None)
    message = str(details.get("message", kind or "reward error"))
    return cls(message, kind, line if isinstance(line, int) else None, details)
