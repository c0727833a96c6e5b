"""Redis catalog: shared by replicas; every change is announced on pub/sub.

Layout, under a configurable key prefix P (tests use a unique one each):

    P:name:<name>   hash   hwm -> highest version ever; rev -> change count;
                           v:<n> -> VersionRow JSON; a:<alias> -> n
    P:names         set    every name with a hash
    P:events        channel  one ChangeEvent JSON per committed change

A change is optimistic: WATCH the name's hash, read it, apply the pure transition, then
MULTI: write the difference and PUBLISH the event, EXEC. The event is part of the same
transaction as the write, so a subscriber never hears of a change that did not happen,
and a replica that reads after hearing sees it. A subscriber that loses its connection
resubscribes and asks its registry to reload everything ("resync"), since events sent
while it was away are gone.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Mapping
from typing import Any, cast

import redis
from redis.typing import EncodableT, FieldT

from model_registry.catalog.base import Catalog, EventCallback, Transition, next_state, row_from_json, row_to_json
from model_registry.records import ChangeEvent
from model_registry.versions import NameState

log = logging.getLogger(__name__)

DEFAULT_PREFIX = "strm:registry"


def _text(reply: Any) -> dict[str, str]:
    """A hash as this catalog's client returns it: str fields and values (decode_responses=True)."""
    return cast("dict[str, str]", reply)


def decode_state(name: str, fields: dict[str, str]) -> NameState:
    versions, aliases = {}, {}
    for key, value in fields.items():
        if key.startswith("v:"):
            row = row_from_json(value)
            versions[row.version] = row
        elif key.startswith("a:"):
            aliases[key[2:]] = int(value)
    return NameState(name, int(fields.get("hwm", 0)), int(fields.get("rev", 0)), versions, aliases)


def encode_diff(old: NameState, new: NameState) -> tuple[dict[str, str], list[str]]:
    """(fields to set, fields to delete) that turn the hash of `old` into that of `new`."""
    put: dict[str, str] = {}
    if new.hwm != old.hwm:
        put["hwm"] = str(new.hwm)
    if new.rev != old.rev:
        put["rev"] = str(new.rev)
    for v, row in new.versions.items():
        if old.versions.get(v) != row:
            put[f"v:{v}"] = row_to_json(row)
    for a, v in new.aliases.items():
        if old.aliases.get(a) != v:
            put[f"a:{a}"] = str(v)
    drop = [f"v:{v}" for v in old.versions if v not in new.versions]
    drop += [f"a:{a}" for a in old.aliases if a not in new.aliases]
    return put, drop


class RedisCatalog(Catalog):

    def __init__(self, url: str = "redis://127.0.0.1:6379/0", prefix: str = DEFAULT_PREFIX,
                 client: redis.Redis | None = None):
        self.prefix = prefix.rstrip(":")
        self.channel = f"{self.prefix}:events"
        self._names_key = f"{self.prefix}:names"
        self._redis = client or redis.Redis.from_url(url, decode_responses=True, health_check_interval=30)
        self._redis.ping()  # fail at construction, with redis's own error, if it is not there
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _key(self, name: str) -> str:
        return f"{self.prefix}:name:{name}"

    def load(self, name: str) -> NameState:
        return decode_state(name, _text(self._redis.hgetall(self._key(name))))

    def load_all(self) -> dict[str, NameState]:
        names: list[str] = sorted(cast("set[str]", self._redis.smembers(self._names_key)))
        pipe = self._redis.pipeline(transaction=False)
        for n in names:
            pipe.hgetall(self._key(n))
        return {n: decode_state(n, _text(fields)) for n, fields in zip(names, pipe.execute()) if fields}

    def transact(self, name: str, fn: Transition, change: ChangeEvent) -> NameState:
        key = self._key(name)
        with self._redis.pipeline(transaction=True) as pipe:
            while True:
                try:
                    pipe.watch(key)
                    old = decode_state(name, _text(pipe.hgetall(key)))
                    new = next_state(old, fn)
                    put, drop = encode_diff(old, new)
                    pipe.multi()
                    if drop:
                        pipe.hdel(key, *drop)
                    if put:
                        pipe.hset(key, mapping=cast("Mapping[FieldT, EncodableT]", put))  # str -> str
                    pipe.sadd(self._names_key, name)
                    pipe.publish(self.channel, change.to_json())
                    pipe.execute()
                    return new
                except redis.WatchError:
                    continue  # someone changed the name meanwhile: recompute on the new state

    # -- pub/sub

    def subscribe(self, callback: EventCallback) -> None:
        """Subscribe now (returns once Redis confirmed), then deliver on a daemon thread."""
        pubsub = self._open_pubsub()
        self._thread = threading.Thread(target=self._listen, args=(pubsub, callback), daemon=True,
                                        name=f"registry-events:{self.prefix}")
        self._thread.start()

    def _open_pubsub(self) -> redis.client.PubSub:
        pubsub = self._redis.pubsub()
        pubsub.subscribe(self.channel)
        # Wait for the confirmation: a change published before it would be missed, and the
        # caller loads the catalog right after subscribing.
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            msg = pubsub.get_message(timeout=0.5)
            if msg and msg["type"] == "subscribe":
                return pubsub
        pubsub.close()
        raise redis.ConnectionError(f"no subscribe confirmation for {self.channel}")

    def _listen(self, pubsub: redis.client.PubSub, callback: EventCallback) -> None:
        backoff = 0.1
        while not self._stop.is_set():
            try:
                msg = pubsub.get_message(timeout=0.1)  # short: close() waits for it
                backoff = 0.1
                if msg is None or msg["type"] != "message":
                    continue
                try:
                    change = ChangeEvent.from_json(msg["data"])
                except (ValueError, KeyError) as exc:
                    log.warning("ignoring a malformed registry event %r: %s", msg["data"], exc)
                    continue
                callback(change)
            except (redis.ConnectionError, redis.TimeoutError, OSError) as exc:
                if self._stop.is_set():
                    break
                log.warning("registry event subscription lost (%s); resubscribing", exc)
                try:
                    pubsub.close()
                except Exception:
                    pass
                time.sleep(backoff)
                backoff = min(backoff * 2, 5.0)
                try:
                    pubsub = self._open_pubsub()
                except (redis.ConnectionError, redis.TimeoutError, OSError):
                    continue
                callback(ChangeEvent("resync", "", origin="", at=time.time(), local=False))
            except Exception:
                log.exception("registry change handler failed")
        try:
            pubsub.close()
        except Exception:
            pass

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self._redis.close()
