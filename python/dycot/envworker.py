"""The env worker: steps a batch of gymnasium envs for the Rust host.

``dycot run/train/fuzz --env gym:<id> --descriptor FILE`` start it as
``python -m dycot.envworker`` and speak to it over its stdin and stdout in little-endian binary
frames (the format is documented once, in the host's ``envs/src/worker/protocol.rs``): a JSON
hello naming the env, the batch size and the descriptor, then one frame per batched reset or
step. The envs auto-reset; an episode's fitness is ``info[fitness_key]`` at its last step when
the descriptor names a ``fitness_key``, else its return under the env's own reward, and each
per-step quantity is ``info[name]``.

Anything the env prints goes to stderr (stdout carries frames only). A Python exception is sent
back as an error frame with its message; the host ends the training that used the worker.
"""

from __future__ import annotations

import json
import os
import struct
import sys
import traceback
from typing import Any, BinaryIO, Dict, List

import numpy as np

VERSION = 1
MAX_ERROR_CHARS = 4000
ERROR_EXCEPTION, ERROR_SHAPE = 0, 1


class ShapeError(Exception):
    """The env's spaces or values do not have the descriptor's shape."""


def _read(inp: BinaryIO, n: int) -> bytes:
    data = inp.read(n)
    if data is None or len(data) < n:
        raise EOFError
    return data


def _size(space: Any) -> int:
    from gymnasium import spaces

    if isinstance(space, spaces.Discrete):
        return 1
    if isinstance(space, spaces.Box):
        return int(np.prod(space.shape, dtype=np.int64))
    raise ShapeError(f"space {type(space).__name__} is not supported: only Box and Discrete")


class Batch:
    """``n`` copies of one gymnasium env with their episode bookkeeping."""

    def __init__(self, env_id: str, n: int, descriptor: Dict[str, Any]) -> None:
        import gymnasium as gym
        from gymnasium import spaces

        self.envs = [gym.make(env_id, max_episode_steps=int(descriptor["max_episode_steps"])) for _ in range(n)]
        self.n = n
        first = self.envs[0]
        self.od = _size(first.observation_space)
        self.ad = _size(first.action_space)
        self.quantities: List[str] = [q["name"] for q in descriptor.get("quantities", [])]
        self.qd = len(self.quantities)
        self.fitness_key = descriptor.get("fitness_key")
        action = descriptor["action"]
        self.discrete = isinstance(first.action_space, spaces.Discrete)
        if self.discrete != (action["kind"] == "discrete"):
            kind = "discrete" if self.discrete else "continuous"
            raise ShapeError(f"the env's action space is {kind} ({first.action_space}); the descriptor's is {action['kind']}")
        if self.discrete and int(first.action_space.n) != int(action["n"]):
            raise ShapeError(f"the env has {first.action_space.n} actions; the descriptor has {action['n']}")
        self.action_shape = getattr(first.action_space, "shape", ())
        self.action_dtype = getattr(first.action_space, "dtype", np.float32)
        self.returns = [0.0] * n
        self.obs = np.zeros((n, self.od), np.float32)
        self.nan_row = [float("nan")] * n
        self.q_pack = struct.Struct(f"<{n * self.qd}f")
        self.d_pack = struct.Struct(f"<{n}d")

    def _flat(self, o: Any) -> np.ndarray:
        a = np.asarray(o, dtype=np.float32).reshape(-1)
        if a.size != self.od:
            raise ShapeError(f"an observation of {a.size} values; the descriptor has {self.od}")
        return a

    def _stack(self, observations: List[Any]) -> np.ndarray:
        """The batch's observations as one ``(n, od)`` float32 array (one conversion)."""
        try:
            a = np.asarray(observations, dtype=np.float32)
        except ValueError:
            a = None
        if a is None or a.size != self.n * self.od:
            for o in observations:
                self._flat(o)
            raise ShapeError("observations of different sizes")
        return a.reshape(self.n, self.od)

    def reset_one(self, i: int, seed: Any, out: np.ndarray) -> None:
        o, _ = self.envs[i].reset(seed=seed)
        out[:] = self._flat(o)
        self.returns[i] = 0.0

    def step(self, actions: np.ndarray) -> bytes:
        rows = actions.tolist()
        reached, resets, rewards, flags, fitness, q = [], [], [], bytearray(self.n), list(self.nan_row), []
        for i, env in enumerate(self.envs):
            act: Any = int(rows[i][0]) if self.discrete else np.asarray(rows[i], self.action_dtype).reshape(self.action_shape)
            o, r, terminated, truncated, info = env.step(act)
            reached.append(o)
            for name in self.quantities:
                if name not in info:
                    raise ShapeError(f"info has no quantity '{name}' (keys: {', '.join(sorted(map(str, info))[:20])})")
                q.append(float(info[name]))
            r = float(r)
            rewards.append(r)
            ret = self.returns[i] + r
            flags[i] = (1 if terminated else 0) | (2 if truncated else 0)
            if terminated or truncated:
                if self.fitness_key is not None:
                    if self.fitness_key not in info:
                        raise ShapeError(f"info has no fitness key '{self.fitness_key}' at the episode's end")
                    fitness[i] = float(info[self.fitness_key])
                else:
                    fitness[i] = ret
                self.returns[i] = 0.0
                resets.append((i, env.reset()[0]))
            else:
                self.returns[i] = ret
        next_obs = self._stack(reached)
        obs = next_obs.copy()
        for i, o in resets:
            obs[i] = self._flat(o)
        self.obs = obs
        return b"".join(
            (
                b"O",
                next_obs.tobytes(),
                obs.tobytes(),
                self.q_pack.pack(*q),
                self.d_pack.pack(*rewards),
                bytes(flags),
                self.d_pack.pack(*fitness),
            )
        )


def _error(kind: int, exc: BaseException) -> bytes:
    if isinstance(exc, ShapeError):
        text = str(exc)
    else:
        text = "".join(traceback.format_exception_only(type(exc), exc)).strip()
        tb = traceback.extract_tb(exc.__traceback__)
        if tb:
            last = tb[-1]
            text += f" (at {os.path.basename(last.filename)}:{last.lineno} in {last.name})"
    data = text[:MAX_ERROR_CHARS].encode("utf-8", "replace")
    return b"E" + struct.pack("<BI", kind, len(data)) + data


def serve(inp: BinaryIO, out: BinaryIO) -> None:
    """Answers frames from ``inp`` on ``out`` until a quit frame or the end of ``inp``."""
    batch = None
    while True:
        try:
            tag = _read(inp, 1)
        except EOFError:
            return
        try:
            if tag == b"H":
                (length,) = struct.unpack("<I", _read(inp, 4))
                hello = json.loads(_read(inp, length))
                batch = Batch(hello["env"], int(hello["n"]), hello["descriptor"])
                reply = b"O" + struct.pack("<5I", VERSION, batch.n, batch.od, batch.ad, batch.qd)
            elif tag == b"Q":
                return
            elif batch is None:
                raise RuntimeError(f"frame {tag!r} before the hello")
            elif tag == b"A":
                (seed,) = struct.unpack("<Q", _read(inp, 8))
                for i in range(batch.n):
                    batch.reset_one(i, (seed + i) % 2**64, batch.obs[i])
                reply = b"O" + batch.obs.tobytes()
            elif tag == b"R":
                i, has_seed, seed = struct.unpack("<IBQ", _read(inp, 13))
                if i >= batch.n:
                    raise RuntimeError(f"env {i} of {batch.n}")
                batch.reset_one(i, seed if has_seed else None, batch.obs[i])
                reply = b"O" + batch.obs[i].tobytes()
            elif tag == b"S":
                actions = np.frombuffer(_read(inp, 4 * batch.n * batch.ad), dtype="<f4").reshape(batch.n, batch.ad)
                reply = batch.step(actions)
            else:
                raise RuntimeError(f"unknown frame {tag!r}")
        except EOFError:
            return
        except ShapeError as e:
            reply = _error(ERROR_SHAPE, e)
        except Exception as e:  # the env's own failure: reported, the host decides
            reply = _error(ERROR_EXCEPTION, e)
        out.write(reply)
        out.flush()


def main() -> None:
    """Runs the worker on this process's stdin and stdout."""
    # Frames own the real stdout; whatever the env prints goes to stderr.
    frames = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    serve(sys.stdin.buffer, frames)


if __name__ == "__main__":
    main()
