"""Routing and handoff: which regional model serves a session, and moving it to the next region.

A session's first model comes from its pin, else its prior position (the registry's tile index),
else the only model there is. After each fix `observe` decides whether the session has left its
model's region, and which model to hand off to. The router decides; it changes no session: the
session's worker applies what it returns (SessionState.put_on, count_outside), and the pipeline
does the handoff (service.pipeline.FramePipeline.hand_off).
"""

from __future__ import annotations

import logging
import threading
from typing import NamedTuple

from pyproj import Geod

from model_registry.errors import ModelNotFound, ValidationFailed
from service.errors import ModelUnavailable, NoModelForPosition
from service.frames import SessionSpec, check_spec
from service.registry_port import ModelRecordLike, RegistryPort
from service.sessions import RecentFrames, SessionState
from strm.runtime.stream import Fix

log = logging.getLogger("strm.service")
_GEOD = Geod(ellps="WGS84")


def distance_outside_m(bbox, lat: float, lon: float) -> float:
    """Metres on the WGS84 ellipsoid from (lat, lon) to the nearest point of the box; 0 inside."""
    near_lat = min(max(lat, bbox.min_lat), bbox.max_lat)
    near_lon = min(max(lon, bbox.min_lon), bbox.max_lon)
    if (near_lat, near_lon) == (lat, lon):
        return 0.0
    return float(_GEOD.inv(lon, lat, near_lon, near_lat)[2])


class Router:
    """Picks a session's first model, then hands off when its own fixes leave the region.

    Hysteresis: a fix counts as outside only `margin_m` beyond the region's box, and only
    `confirm` consecutive outside fixes trigger a handoff; a fix back inside resets the count.
    A pinned session never hands off.
    """

    def __init__(self, registry: RegistryPort, margin_m: float, confirm: int, *, handoff_frames: int | None = None,
                 keep_within_m: float | None = None):
        self.registry = registry
        self.margin_m = margin_m
        self.confirm = confirm
        self.handoff_frames = handoff_frames  # frames kept for a handoff; None: the model's seq_len
        self.keep_within_m = keep_within_m  # keep them only this near another region; None: always
        self._records: dict[str, ModelRecordLike] = {}
        self._neighbours: dict[tuple, bool] = {}  # (model, ~100 m cell) -> another region is near
        self._lock = threading.Lock()

    def forget(self, *_args, **_kwargs) -> None:
        """Drop cached records and neighbourhoods (the registry's on_change hook)."""
        with self._lock:
            self._records.clear()
            self._neighbours.clear()

    def keeps_frames(self, state: SessionState, fix: Fix) -> bool:
        """Whether the session should keep frames for a handoff: never when pinned (it never hands
        off), else while another model's region lies within keep_within_m of the fix."""
        if state.pin:
            return False
        if self.keep_within_m is None:
            return True
        key = (state.model_ref, round(fix.lat, 3), round(fix.lon, 3))
        with self._lock:
            near = self._neighbours.get(key)
        if near is None:
            r = self.keep_within_m
            north, east = _GEOD.fwd(fix.lon, fix.lat, 0.0, r)[1], _GEOD.fwd(fix.lon, fix.lat, 90.0, r)[0]
            south, west = _GEOD.fwd(fix.lon, fix.lat, 180.0, r)[1], _GEOD.fwd(fix.lon, fix.lat, 270.0, r)[0]
            box = (max(south, -90.0), max(west, -180.0), min(north, 90.0), min(east, 180.0))
            near = any(rec.ref != state.model_ref for rec in self.registry.resolve_bbox(*box))
            with self._lock:
                if len(self._neighbours) > 65_536:
                    self._neighbours.clear()
                self._neighbours[key] = near
        return near

    def record(self, ref: str) -> ModelRecordLike:
        with self._lock:
            rec = self._records.get(ref)
        if rec is None:
            try:
                rec = self.registry.get(ref)
            except ModelNotFound as exc:
                raise ModelUnavailable(f"model {ref} is no longer in the registry") from exc
            with self._lock:
                self._records[ref] = rec
        return rec

    def covering(self, lat: float, lon: float, what: str = "the position") -> ModelRecordLike:
        """The most specific model whose region holds the point."""
        found = self.registry.resolve(lat, lon)
        if not found:
            raise NoModelForPosition(lat, lon, f"no registered model covers {what} lat={lat:.6f} lon={lon:.6f}")
        return found[0]

    def pick(self, spec: SessionSpec) -> ModelRecordLike:
        check_spec(spec)
        if spec.model:
            return self.registry.get(spec.model)
        if spec.prior is not None:
            return self.covering(*spec.prior[:2], what="the prior")
        names = sorted({r.name for r in self.registry.list()})
        if len(names) == 1:  # a one-region deployment needs no prior
            return self.registry.get(names[0])
        if not names:
            raise ModelNotFound("", "the registry holds no model yet: upload one first")
        raise ValidationFailed(
            [f"a prior position or a model pin is needed to choose among {len(names)} models"], subject="session"
        )

    def assignment(self, rec: ModelRecordLike) -> Assignment:
        """What putting a session on `rec` takes (SessionState.put_on): its ref, and a ring for the frames
        a later handoff re-encodes."""
        cap = self.handoff_frames if self.handoff_frames is not None else rec.manifest.seq_len
        return Assignment(rec.ref, RecentFrames(cap, 0.9 * rec.manifest.frame_interval_s))

    def reroute(self, state: SessionState) -> Assignment | None:
        """A resumed session whose model was deleted meanwhile: its pin again, else the model covering
        its last fix (or its prior). None while its model is still there."""
        try:
            if state.model_ref is not None:
                self.record(state.model_ref)
                return None
            raise ModelUnavailable(f"session {state.session_id} is on no model")
        except ModelUnavailable:
            pos = state.last_fix[1:3] if state.last_fix else (state.prior[:2] if state.prior else None)
            if state.pin:
                rec = self.registry.get(state.pin)
            elif pos is None:
                raise
            else:
                rec = self.covering(*pos, what="the session's last position")
        return self.assignment(rec)

    def observe(self, state: SessionState, fix: Fix) -> RouteDecision:
        """After each fix: how many fixes in a row are now outside the region, and the model to hand
        off to, if it is time."""
        if state.pin or state.model_ref is None:
            return RouteDecision(0, None)
        region = self.record(state.model_ref).manifest.region_bbox
        if distance_outside_m(region, fix.lat, fix.lon) <= self.margin_m:
            return RouteDecision(0, None)
        outside = state.outside + 1
        if outside < self.confirm:
            return RouteDecision(outside, None)
        for rec in self.registry.resolve(fix.lat, fix.lon):
            if rec.ref != state.model_ref:
                return RouteDecision(0, rec)
        return RouteDecision(outside, None)  # nothing else covers the fix: stay on the current model


class Assignment(NamedTuple):
    """A model for a session (SessionState.put_on)."""

    model_ref: str
    recent: RecentFrames


class RouteDecision(NamedTuple):
    """Router.observe: fixes in a row outside the region (SessionState.count_outside), and where to go."""

    outside: int
    target: ModelRecordLike | None
