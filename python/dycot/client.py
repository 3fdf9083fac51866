"""The same :class:`dycot.Reward` interface against a running ``dycot serve``.

>>> client = dycot.Client("http://127.0.0.1:8080", token)
>>> r = client.Reward(code, env="cartpole")      # was: dycot.Reward(code, env="cartpole")
>>> rewards, parts = r.evaluate(obs, action, next_obs, terminated)

The reward is compiled and checked by the service (``POST /v1/rewards``); ``evaluate`` sends
the ABI's binary records (``application/octet-stream``) in one request per call, within a
service session of its own, so ``State`` persists across calls as it does locally. The
service's errors arrive as the same :mod:`dycot.errors` classes.
"""

from __future__ import annotations

import json
import secrets
import urllib.error
import urllib.parse
import urllib.request
from typing import Any, Dict, List, Mapping, Optional, Tuple

import numpy as np

from . import Descriptor, DescriptorLike, _Columns, errors

#: Largest answer body read from the service (bytes); a larger one is refused unread.
MAX_ANSWER_BYTES = 64 << 20


class ServiceError(Exception):
    """The service refused a request for a reason that is not the reward's (auth, quota, a
    bad request); ``status`` is the HTTP status and ``details`` the service's error object."""

    def __init__(self, status: int, details: Dict[str, Any]):
        super().__init__(f"HTTP {status}: {details.get('kind', '?')}: {details.get('message', '')}")
        self.status = status
        self.details = details


class Client:
    """A ``dycot serve`` endpoint (``url``, e.g. ``http://127.0.0.1:8080``) and a tenant's
    bearer ``token``."""

    def __init__(self, url: str, token: str, timeout: float = 120.0):
        parsed = urllib.parse.urlparse(url)
        if parsed.scheme not in ("http", "https") or not parsed.netloc:
            raise ValueError(f"url must be http(s)://host:port, got {url!r}")
        self.url = url.rstrip("/")
        self._token = token
        self.timeout = timeout

    def _request(self, method: str, path: str, body: Optional[bytes] = None, content_type: str = "application/json") -> Tuple[bytes, str]:
        req = urllib.request.Request(self.url + path, data=body, method=method)
        req.add_header("Authorization", f"Bearer {self._token}")
        if body is not None:
            req.add_header("Content-Type", content_type)
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as res:
                return _read_bounded(res), res.headers.get_content_type()
        except urllib.error.HTTPError as e:
            raw = _read_bounded(e)
            try:
                err = json.loads(raw).get("error", {})
            except ValueError:
                err = {"kind": "http", "message": raw[:200].decode("utf-8", "replace")}
            if e.code == 422 and isinstance(err, dict) and err.get("kind") in errors._BY_KIND:
                raise errors.from_details(err) from None
            raise ServiceError(e.code, err if isinstance(err, dict) else {"message": str(err)}) from None

    def _json(self, method: str, path: str, payload: Optional[Mapping[str, Any]] = None) -> Any:
        body = json.dumps(payload).encode() if payload is not None else None
        raw, _ = self._request(method, path, body)
        return json.loads(raw)

    def envs(self) -> List[str]:
        """The env ids the service knows."""
        return [str(e) for e in self._json("GET", "/v1/envs")["envs"]]

    def Reward(
        self,
        code: str,
        env: Optional[str] = None,
        descriptor: Optional[DescriptorLike] = None,
        lang: str = "rust",
    ) -> "RemoteReward":  # noqa: N802  (named like the class it stands in for)
        """Compiles and checks ``code`` on the service; the result evaluates like a local
        :class:`dycot.Reward`. ``descriptor=`` sends an env described by the caller."""
        if (env is None) == (descriptor is None):
            raise ValueError("give exactly one of env= and descriptor=")
        if env is not None:
            d = Descriptor.from_dict(self._json("GET", f"/v1/envs/{urllib.parse.quote(env, safe='')}"))
            payload: Dict[str, Any] = {"env": env, "lang": lang, "code": code}
        else:
            from . import _resolve

            d = _resolve(None, descriptor)
            payload = {"descriptor": d.to_dict(), "lang": lang, "code": code}
        created = self._json("POST", "/v1/rewards", payload)
        info = self._json("GET", f"/v1/rewards/{urllib.parse.quote(str(created['id']), safe='')}")
        return RemoteReward(self, str(created["id"]), d, list(info.get("components", [])), created.get("check"))


class RemoteReward:
    """A reward held by the service; :meth:`evaluate` as :meth:`dycot.Reward.evaluate`."""

    def __init__(self, client: Client, reward_id: str, descriptor: Descriptor, components: List[str], check: Any):
        self._client = client
        self.id = reward_id
        self._descriptor = descriptor
        self._components = components
        self._session = "py-" + secrets.token_hex(8)
        self.check_report = check

    @property
    def components(self) -> List[str]:
        """The reward's component names, in output order."""
        return list(self._components)

    @property
    def descriptor(self) -> Descriptor:
        """The env interface the reward was compiled for."""
        return self._descriptor

    def evaluate(self, obs, action, next_obs, terminated, truncated=None, episode_start=None, quantities=None, env_index=None) -> Tuple[np.ndarray, Dict[str, np.ndarray]]:
        """As :meth:`dycot.Reward.evaluate`, one request to the service."""
        obs, action, next_obs, flags, quantities, env_index = _Columns.prepare(
            self._descriptor, obs, action, next_obs, terminated, truncated, episode_start, quantities, env_index
        )
        n = obs.shape[0]
        records = np.concatenate(
            [env_index.astype(np.float32).reshape(n, 1), flags, obs, action, next_obs, quantities], axis=1
        )
        body = np.ascontiguousarray(records, dtype="<f4").tobytes()
        raw, _ = self._client._request(
            "POST", f"/v1/rewards/{urllib.parse.quote(self.id, safe='')}/evaluate?session={self._session}", body, "application/octet-stream"
        )
        c = len(self._components)
        values = np.frombuffer(raw, dtype="<f4").astype(np.float32)
        if values.size != n * (1 + c):
            raise ServiceError(200, {"kind": "bad_answer", "message": f"{values.size} values for {n} transitions and {c} components"})
        comps = values[n:].reshape(c, n)
        return values[:n].copy(), {name: comps[k].copy() for k, name in enumerate(self._components)}

    def reset(self) -> None:
        """Forgets every env slot's ``State`` (a new service session)."""
        self._session = "py-" + secrets.token_hex(8)


def _read_bounded(res: Any) -> bytes:
    data = res.read(MAX_ANSWER_BYTES + 1)
    if len(data) > MAX_ANSWER_BYTES:
        raise ServiceError(200, {"kind": "too_large", "message": f"the answer is over {MAX_ANSWER_BYTES} bytes"})
    return data
