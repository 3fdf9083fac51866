"""DyCoT-RE's sandbox from Python: LLM-written reward code, compiled and run in isolation.

A reward snippet (Rust or AssemblyScript, the same code ``dycot reward check`` takes) is
compiled to WebAssembly by a compiler running in an OS jail, then run by wasmtime under fuel,
memory, stack and deadline limits. Nothing the snippet does reaches this interpreter: an
infinite loop ends as :class:`dycot.errors.Trap`, a file read is refused before compiling
(:class:`dycot.errors.Rejected`), a NaN is an :class:`dycot.errors.InvalidOutput`.

>>> import numpy as np, dycot
>>> r = dycot.Reward('''
... fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
...     c.add("upright", 1.0 - t.next.pole_angle().abs() / 0.2095);
...     c.get("upright")
... }''', env="cartpole")
>>> obs = np.zeros((2, 4), np.float32)
>>> rewards, parts = r.evaluate(obs, [0, 1], obs, [False, False], quantities=[[-10, 1], [10, 2]])
>>> rewards.tolist(), list(parts)
([1.0, 1.0], ['upright'])

Modules: :mod:`dycot.errors` (the exception classes), :mod:`dycot.gym` (a gymnasium wrapper
that swaps an env's reward for a sandboxed one), :class:`dycot.Client` (the same ``Reward``
against a running ``dycot serve``).
"""

from __future__ import annotations

import itertools
import json
import os
import re
import threading
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from . import _native, errors
from .errors import (
    AbiError,
    CompileError,
    CompilerCrash,
    CompilerLimit,
    DescriptorError,
    HostIOError,
    InvalidOutput,
    JailError,
    Misuse,
    Rejected,
    RewardError,
    ToolchainMissing,
    Trap,
)

__all__ = [
    "envs",
    "describe",
    "Descriptor",
    "Reward",
    "Client",
    "errors",
    "MAX_ENV_INDEX",
] + [name for name in errors.__all__ if name != "from_details"]

#: Largest env slot (``env_index``) a transition may name; ``State`` is kept per slot.
MAX_ENV_INDEX: int = _native.MAX_ENV_INDEX

ArrayLike = Any


def envs() -> List[str]:
    """The ids of the built-in envs (``cartpole``, ``bipedal_walker``, ...)."""
    return list(_native.envs())


def describe(env_id: str) -> Dict[str, Any]:
    """The descriptor of built-in env ``env_id`` as a dict (what ``dycot env describe`` prints).

    ``env_id`` may also be the gymnasium id the env reproduces (``"CartPole-v1"``).
    """
    return json.loads(_native.describe_json(env_id))


_IDENT = re.compile(r"[^a-z0-9_]+")


def _ident(text: str) -> str:
    """``text`` as a snake_case identifier (``"Pendulum-v1"`` -> ``"pendulum_v1"``)."""
    s = _IDENT.sub("_", re.sub(r"([a-z0-9])([A-Z])", r"\1_\2", text).lower()).strip("_")
    if not s or s[0].isdigit():
        s = "env_" + s
    return s[:64]


def _range(low: float, high: float) -> Optional[List[float]]:
    return [float(low), float(high)] if np.isfinite(low) and np.isfinite(high) else None


class Descriptor:
    """An env's interface: every value a reward may read, with meaning, unit and range.

    The same JSON ``dycot env describe`` prints and ``--env my_env.json`` reads, validated the
    same way (:class:`dycot.errors.DescriptorError` when it is not usable). Make one from a
    built-in env (:meth:`builtin`), a file (:meth:`from_file`), a dict (:meth:`from_dict`) or a
    gymnasium env (:meth:`from_gymnasium`), edit its dict, and save it for the CLI
    (:meth:`save`).
    """

    __slots__ = ("_native",)

    def __init__(self, native: "_native.Descriptor"):
        self._native = native

    @classmethod
    def builtin(cls, env_id: str) -> "Descriptor":
        """The descriptor of built-in env ``env_id`` (or the gymnasium id it reproduces)."""
        return cls(_native.Descriptor.builtin(env_id))

    @classmethod
    def from_file(cls, path: Union[str, "os.PathLike[str]"]) -> "Descriptor":
        """Reads and validates a descriptor JSON file (at most 1 MiB)."""
        return cls(_native.Descriptor.from_file(os.fspath(path)))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Descriptor":
        """Validates a descriptor given as a dict (the JSON's structure; unknown keys are errors)."""
        try:
            text = json.dumps(d, allow_nan=False)
        except (TypeError, ValueError) as e:
            raise DescriptorError(f"the descriptor is not JSON data: {e}", "descriptor", None, {"kind": "descriptor", "message": str(e)}) from None
        return cls(_native.Descriptor.from_json(text))

    @classmethod
    def from_gymnasium(
        cls,
        env: Any,
        names: Union[Sequence[str], Mapping[str, Sequence[str]]],
        meanings: Optional[Mapping[str, str]] = None,
        *,
        units: Optional[Mapping[str, str]] = None,
        task: Optional[str] = None,
        success: Optional[float] = None,
        fitness: Optional[str] = None,
        id: Optional[str] = None,
        max_episode_steps: Optional[int] = None,
        quantities: Optional[Sequence[str]] = None,
        fitness_key: Optional[str] = None,
    ) -> "Descriptor":
        """Derives a descriptor from a gymnasium env's spaces.

        ``names`` names each observation value (a list, one per flattened value of a ``Box``,
        one for a ``Discrete`` observation), or is a dict with ``"observation"`` and, for a
        ``Box`` action, ``"action"`` lists (default ``action_0``, ``action_1``, ...). Ranges come
        from the spaces (infinite bounds: no range). ``meanings`` and ``units`` map a name to
        its text (default: the name in words, ``-``); ``task``, ``fitness``, ``success`` (the
        episode fitness counted as a success; default the spec's ``reward_threshold``, else 0),
        ``id`` (default from the spec's id) and ``max_episode_steps`` (default the spec's, else
        1000) fill the rest. ``quantities`` names ``info`` keys the env sets every step (each a
        per-step quantity reward code may read), and ``fitness_key`` the ``info`` key whose
        value at an episode's last step is its fitness (default: the episode's return), as
        ``dycot run --env gym:<id>`` measures it. Observation spaces other than ``Box``/``Discrete`` and action
        spaces other than ``Discrete``/``Box`` raise ``ValueError``.
        """
        from gymnasium import spaces  # optional dependency: only this method needs it

        meanings = dict(meanings or {})
        units = dict(units or {})
        if isinstance(names, Mapping):
            obs_names = list(names.get("observation", []))
            act_names = list(names["action"]) if "action" in names else None
        elif isinstance(names, str):
            raise ValueError("names must be a list of observation names (or a dict with 'observation' and 'action' lists)")
        else:
            obs_names, act_names = list(names), None
        for n in obs_names + (act_names or []):
            if not isinstance(n, str):
                raise ValueError(f"names: {n!r} is not a string; names are snake_case identifiers")
        spec = getattr(env, "spec", None)
        ref = getattr(spec, "id", None) or type(getattr(env, "unwrapped", env)).__name__

        def field(name: str, rng: Optional[List[float]], default: str) -> Dict[str, Any]:
            return {
                "name": name,
                "meaning": meanings.get(name, default),
                "unit": units.get(name, "-"),
                "range": rng,
            }

        os_ = env.observation_space
        if isinstance(os_, spaces.Box):
            low, high = np.broadcast_to(os_.low, os_.shape).reshape(-1), np.broadcast_to(os_.high, os_.shape).reshape(-1)
            if len(obs_names) != low.size:
                raise ValueError(f"names: {len(obs_names)} observation names for a Box of {low.size} values {tuple(os_.shape)}")
            observation = [field(n, _range(lo, hi), n.replace("_", " ")) for n, lo, hi in zip(obs_names, low, high)]
        elif isinstance(os_, spaces.Discrete):
            if len(obs_names) != 1:
                raise ValueError("names: a Discrete observation is one value; give one name")
            lo = int(os_.start)
            observation = [field(obs_names[0], [lo, lo + int(os_.n) - 1], obs_names[0].replace("_", " ") + " (an integer)")]
        else:
            raise ValueError(f"observation space {type(os_).__name__} is not supported: only Box and Discrete (flatten others with a gymnasium wrapper)")

        as_ = env.action_space
        if isinstance(as_, spaces.Discrete):
            if int(as_.start) != 0:
                raise ValueError("a Discrete action space must start at 0")
            action: Dict[str, Any] = {"kind": "discrete", "n": int(as_.n), "meanings": [meanings.get(f"action_{i}", f"action {i}") for i in range(int(as_.n))]}
        elif isinstance(as_, spaces.Box):
            low, high = np.broadcast_to(as_.low, as_.shape).reshape(-1), np.broadcast_to(as_.high, as_.shape).reshape(-1)
            act_names = act_names or [f"action_{i}" for i in range(low.size)]
            if len(act_names) != low.size:
                raise ValueError(f"names['action']: {len(act_names)} names for a Box of {low.size} actions")
            action = {"kind": "continuous", "dims": [field(n, _range(lo, hi), n.replace("_", " ")) for n, lo, hi in zip(act_names, low, high)]}
        else:
            raise ValueError(f"action space {type(as_).__name__} is not supported: only Discrete and Box")

        quantity_fields = [field(q, None, q.replace("_", " ")) for q in (quantities or [])]
        for q in quantities or []:
            if not isinstance(q, str):
                raise ValueError(f"quantities: {q!r} is not a string; quantities are info keys")
        threshold = success if success is not None else getattr(spec, "reward_threshold", None)
        threshold = float(threshold) if threshold is not None else 0.0
        steps = max_episode_steps or getattr(spec, "max_episode_steps", None) or 1000
        default_fitness = (
            f"the value of info['{fitness_key}'] at the episode's last step"
            if fitness_key
            else "the episode's return under the environment's own reward"
        )
        d: Dict[str, Any] = {
                "id": id or _ident(ref),
                "reference": ref,
                "task": task or f"Maximise the episode return of the gymnasium environment {ref}.",
                "observation": observation,
                "action": action,
                "quantities": quantity_fields,
                "max_episode_steps": int(steps),
                "fitness": fitness or default_fitness,
                "success": {"description": f"an episode fitness of at least {threshold}", "fitness_threshold": threshold},
                "builtin_reward": "the environment's own reward",
            }
        if fitness_key:
            d["fitness_key"] = fitness_key
        return cls.from_dict(d)

    def to_dict(self) -> Dict[str, Any]:
        """The descriptor as a dict (its JSON structure)."""
        return json.loads(self._native.to_json())

    def to_json(self) -> str:
        """The descriptor as JSON text, as ``dycot env describe --json`` prints it."""
        return self._native.to_json()

    def save(self, path: Union[str, "os.PathLike[str]"]) -> None:
        """Writes the descriptor's JSON to ``path``, for ``dycot ... --env path.json``."""
        tmp = os.fspath(path) + ".tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(self._native.to_json())
            f.write("\n")
        os.replace(tmp, path)

    @property
    def id(self) -> str:
        """The env id."""
        return self._native.id

    @property
    def obs_dim(self) -> int:
        """Observation length."""
        return self._native.obs_dim

    @property
    def action_dim(self) -> int:
        """Words one action takes (1 for a discrete action)."""
        return self._native.action_dim

    @property
    def quantity_dim(self) -> int:
        """Number of per-step quantities the env computes."""
        return self._native.quantity_dim

    @property
    def discrete(self) -> bool:
        """Whether the action is one discrete index."""
        return self._native.discrete

    @property
    def built_in(self) -> bool:
        """Whether this is exactly a built-in env's descriptor (fuzzing needs one)."""
        return self._native.built_in

    def __reduce__(self):
        return (_descriptor_from_json, (self.to_json(),))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Descriptor) and self._native == other._native

    def __hash__(self) -> int:
        return hash(self._native.to_json())

    def __repr__(self) -> str:
        return repr(self._native)


def _descriptor_from_json(text: str) -> Descriptor:
    return Descriptor(_native.Descriptor.from_json(text))


DescriptorLike = Union[Descriptor, Mapping[str, Any], str, "os.PathLike[str]"]


def _resolve(env: Optional[str], descriptor: Optional[DescriptorLike]) -> Descriptor:
    if (env is None) == (descriptor is None):
        raise ValueError("give exactly one of env= (a built-in env id) and descriptor= (a Descriptor, dict or JSON file)")
    if env is not None:
        return Descriptor.builtin(env)
    if isinstance(descriptor, Descriptor):
        return descriptor
    if isinstance(descriptor, Mapping):
        return Descriptor.from_dict(descriptor)
    return Descriptor.from_file(descriptor)  # type: ignore[arg-type]


def _numeric(name: str, x: ArrayLike, dtype: Any) -> np.ndarray:
    """``x`` as a C-contiguous array of ``dtype``, refusing what is not plain numbers (strings,
    objects, complex values) and float values that float32 cannot hold."""
    a = np.asarray(x)
    if a.dtype.kind not in "biuf":
        raise ValueError(f"`{name}` must hold numbers, got dtype {a.dtype}")
    if not (a.dtype.kind == "f" and a.dtype.itemsize > 4 and dtype is np.float32):
        return np.ascontiguousarray(a, dtype=dtype)  # no value of these overflows float32
    with np.errstate(over="ignore"):  # an overflow is reported below, as an error
        out = np.ascontiguousarray(a, dtype=dtype)
        overflow = np.isinf(out) & np.isfinite(a)
        if overflow.any():
            at = tuple(int(i) for i in np.argwhere(overflow)[0])
            raise ValueError(f"`{name}`{list(at)} = {a[at]!r} is too large for float32")
    return out


class _Columns:
    """Batched transition arguments as the C-contiguous float32 arrays the engine reads,
    with shapes checked against the descriptor (the engine checks them again)."""

    @staticmethod
    def prepare(d: Descriptor, obs, action, next_obs, terminated, truncated, episode_start, quantities, env_index):
        obs = _numeric("obs", obs, np.float32)
        if obs.ndim != 2 or obs.shape[1] != d.obs_dim:
            raise ValueError(f"`obs` has shape {obs.shape}; expected (n, {d.obs_dim})")
        n = obs.shape[0]
        next_obs = _numeric("next_obs", next_obs, np.float32)
        if next_obs.shape != (n, d.obs_dim):
            raise ValueError(f"`next_obs` has shape {next_obs.shape}; expected ({n}, {d.obs_dim})")
        action = _numeric("action", action, np.float32)
        if action.ndim == 1 and d.action_dim == 1 and action.shape[0] == n:
            action = action.reshape(n, 1)
        if action.shape != (n, d.action_dim):
            raise ValueError(f"`action` has shape {action.shape}; expected ({n}, {d.action_dim})")
        flags = np.zeros((n, 3), dtype=np.float32)
        for k, (name, col) in enumerate((("episode_start", episode_start), ("terminated", terminated), ("truncated", truncated))):
            if col is None:
                continue
            col = _numeric(name, col, np.float32).reshape(-1)
            if col.shape[0] != n:
                raise ValueError(f"`{name}` has {col.shape[0]} values for {n} transitions")
            flags[:, k] = col
        if quantities is None:
            if d.quantity_dim:
                raise ValueError(f"env `{d.id}` declares {d.quantity_dim} per-step quantities: pass quantities= (n, {d.quantity_dim})")
            quantities = np.zeros((n, 0), dtype=np.float32)
        else:
            quantities = _numeric("quantities", quantities, np.float32)
            if quantities.shape != (n, d.quantity_dim):
                raise ValueError(f"`quantities` has shape {quantities.shape}; expected ({n}, {d.quantity_dim})")
        if env_index is None:
            if n > MAX_ENV_INDEX + 1:
                raise ValueError(f"{n} transitions: pass env_index= (each transition's env slot, 0..{MAX_ENV_INDEX})")
            env_index = np.arange(n, dtype=np.int64)
        else:
            raw = np.asarray(env_index)
            if raw.dtype.kind not in "iu":
                raise ValueError(f"`env_index` must hold integers (env slots 0..{MAX_ENV_INDEX}), got dtype {raw.dtype}")
            if raw.ndim == 0:
                raw = np.full(n, raw, dtype=np.int64)
            elif raw.dtype.kind == "u" and raw.size and raw.max() > MAX_ENV_INDEX:
                # Named here: as int64 the value could wrap; the engine checks every other slot.
                i = int(np.argmax(raw > MAX_ENV_INDEX))
                raise ValueError(f"env_index[{i}] = {raw.reshape(-1)[i]}: env slots are 0..={MAX_ENV_INDEX}")
            env_index = np.ascontiguousarray(raw, dtype=np.int64)
        return obs, action, next_obs, flags, quantities, env_index


class Reward:
    """A reward snippet compiled in the jail and ready to run in the sandbox.

    ``Reward(code, env="cartpole")`` or ``Reward(code, descriptor=d)`` (a :class:`Descriptor`,
    a dict or a JSON file path) compiles ``code`` (``lang="rust"`` or ``"as"``) under
    ``limits`` (a dict; keys ``fuel_per_transition``, ``deadline_seconds``, ``memory_bytes``,
    ``max_wasm_stack``, ``max_batch``, ``max_abs_output``; default: the CLI's limits). Compiled
    modules are cached (``~/.cache/dycot/wasm``), so the same code compiles once.

    Raises a :class:`dycot.errors.RewardError` subclass when the code is not usable. The object
    keeps one sandboxed instance whose ``State`` persists per env slot across
    :meth:`evaluate` calls, as in training; it is safe to call from several threads (calls
    run one at a time, with the GIL released while wasm runs), and picklable (a copy
    recompiles, from the cache).
    """

    def __init__(
        self,
        code: str,
        env: Optional[str] = None,
        descriptor: Optional[DescriptorLike] = None,
        lang: str = "rust",
        limits: Optional[Mapping[str, Any]] = None,
    ):
        d = _resolve(env, descriptor)
        self._descriptor = d
        self._limits = dict(limits) if limits is not None else None
        self._native = _native.Reward(code, d._native, lang, self._limits)
        self._slots = itertools.count()
        self._slot_lock = threading.Lock()

    @property
    def components(self) -> List[str]:
        """The reward's component names, in output order."""
        return list(self._native.components)

    @property
    def descriptor(self) -> Descriptor:
        """The env interface the reward was compiled for."""
        return self._descriptor

    @property
    def code(self) -> str:
        """The snippet's source."""
        return self._native.code

    @property
    def lang(self) -> str:
        """``"rust"`` or ``"as"``."""
        return self._native.lang

    @property
    def wasm_hash(self) -> str:
        """The compiled module's hash (its cache key)."""
        return self._native.wasm_hash

    def evaluate(
        self,
        obs: ArrayLike,
        action: ArrayLike,
        next_obs: ArrayLike,
        terminated: ArrayLike,
        truncated: Optional[ArrayLike] = None,
        episode_start: Optional[ArrayLike] = None,
        quantities: Optional[ArrayLike] = None,
        env_index: Optional[ArrayLike] = None,
    ) -> Tuple[np.ndarray, Dict[str, np.ndarray]]:
        """Rewards of a batch of ``n`` transitions: ``(rewards, components)``.

        ``obs`` and ``next_obs`` are ``(n, obs_dim)``; ``action`` is ``(n, action_dim)`` (or
        ``(n,)`` for a discrete action); ``terminated``, ``truncated`` and ``episode_start``
        are ``(n,)`` booleans (default False); ``quantities`` is ``(n, quantity_dim)`` for envs
        that declare per-step quantities; ``env_index`` is each transition's env slot
        (default ``0..n-1``): ``State`` is kept per slot and reset where ``episode_start`` is
        set. Any numeric dtype is accepted (converted to float32 in one vectorised copy).

        Returns the rewards as a float32 array of shape ``(n,)`` and a dict from component
        name to its float32 array ``(n,)``. Raises :class:`dycot.errors.Trap` (naming the
        transition where the replay finds it) or :class:`dycot.errors.InvalidOutput`; the
        reward stays usable afterwards with fresh ``State``.
        """
        cols = _Columns.prepare(self._descriptor, obs, action, next_obs, terminated, truncated, episode_start, quantities, env_index)
        rewards, comps = self._native.evaluate(*cols)
        return rewards, {name: comps[k] for k, name in enumerate(self._native.components)}

    def reset(self) -> None:
        """Forgets every env slot's ``State``."""
        self._native.reset()

    def check(self) -> Dict[str, Any]:
        """The smoke check ``dycot reward check --json`` runs: random-policy transitions in
        the env (sampled from the descriptor's ranges for an env known only by its
        descriptor) and adversarial probes; its report as a dict (``ok``, ``outputs``,
        ``probes``, ``error``, ...)."""
        return json.loads(self._native.check())

    def fuzz(
        self,
        seconds: float = 10.0,
        policy: Optional[Union[str, "os.PathLike[str]"]] = None,
        *,
        executions: Optional[int] = None,
        seed: int = 0,
        coverage: bool = True,
        stop_on_finding: bool = False,
    ) -> Dict[str, Any]:
        """Fuzzes the reward as ``dycot fuzz --json`` does, for ``seconds`` (or ``executions``
        transitions), coverage-guided unless ``coverage=False``, optionally with a trained
        policy checkpoint driving one rollout slot, stopping at the first finding when
        ``stop_on_finding``; returns the report as a dict (``ok``,
        ``findings`` with shrunk counterexamples, ``coverage``, ...). Needs a built-in env."""
        pol = os.fspath(policy) if policy is not None else None
        return json.loads(self._native.fuzz(float(seconds), executions, int(seed), bool(coverage), pol, bool(stop_on_finding)))

    def claim_slot(self) -> int:
        """A fresh env slot (``env_index``) for one stream of transitions, such as one env
        of a vector env; raises ``ValueError`` after ``MAX_ENV_INDEX + 1`` claims."""
        with self._slot_lock:
            slot = next(self._slots)
        if slot > MAX_ENV_INDEX:
            raise ValueError(f"all {MAX_ENV_INDEX + 1} env slots of this reward are claimed; make another Reward")
        return slot

    def __reduce__(self):
        return (_rebuild, (self.code, self._descriptor.to_json(), self.lang, self._limits))

    def __repr__(self) -> str:
        return f"Reward(env={self._descriptor.id!r}, lang={self.lang!r}, components={self.components!r})"


def _rebuild(code: str, descriptor_json: str, lang: str, limits: Optional[Dict[str, Any]]) -> Reward:
    return Reward(code, descriptor=json.loads(descriptor_json), lang=lang, limits=limits)


from .client import Client  # noqa: E402  (uses Reward's helpers above)
