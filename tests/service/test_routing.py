"""Unit tests of service/routing.py: which region's model serves a session, and when it hands off."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from model_registry.errors import ValidationFailed
from service.sessions import SessionState
from strm.bundle.manifest import BBox


class _Rec(SimpleNamespace):
    @property
    def ref(self):
        return f"{self.name}@{self.version}"


class _Reg:
    """Two adjacent regions for the Router; the real registry is used end to end."""

    def __init__(self):
        self.recs = {
            "west@1": _Rec(name="west", version=1, retired=False,
                           manifest=SimpleNamespace(region_bbox=BBox(min_lat=0, min_lon=0, max_lat=1, max_lon=1))),
            "east@1": _Rec(name="east", version=1, retired=False,
                           manifest=SimpleNamespace(region_bbox=BBox(min_lat=0, min_lon=1, max_lat=1, max_lon=2))),
        }

    def get(self, ref):
        return self.recs[ref if "@" in ref else f"{ref}@1"]

    def resolve(self, lat, lon):
        return [r for r in self.recs.values() if r.manifest.region_bbox.contains(lat, lon)]

    def list(self, name=None, include_retired=False):
        return list(self.recs.values())

    def resolve_bbox(self, min_lat, min_lon, max_lat, max_lon):
        return [r for r in self.recs.values() if r.manifest.region_bbox.min_lat <= max_lat and min_lat <=
                r.manifest.region_bbox.max_lat and r.manifest.region_bbox.min_lon <= max_lon and min_lon <=
                r.manifest.region_bbox.max_lon]


def test_frames_for_a_handoff_are_kept_only_while_another_region_is_near():
    from service.routing import Router

    router = Router(_Reg(), margin_m=100.0, confirm=3, keep_within_m=2000.0)
    st = SessionState(session_id="sess-keep1", model_ref="west@1")

    def fix(lon):
        return SimpleNamespace(lat=0.5, lon=lon)

    assert router.keeps_frames(st, fix(0.995))  # 556 m from the east region
    assert not router.keeps_frames(st, fix(0.5))  # 55 km from it
    pinned = SessionState(session_id="sess-keep2", model_ref="west@1", pin="west")
    assert not router.keeps_frames(pinned, fix(0.995))  # a pinned session never hands off
    assert Router(_Reg(), 100.0, 3, keep_within_m=None).keeps_frames(st, fix(0.5))  # None: always


def test_router_hands_off_with_hysteresis():
    from service.routing import Router

    router = Router(_Reg(), margin_m=100.0, confirm=3)
    st = SessionState(session_id="sess-route", model_ref="west@1")

    def fix(lon):
        return SimpleNamespace(lat=0.5, lon=lon)


    def observe(state, f):  # as the pipeline does: the router decides, the session keeps the count
        decision = router.observe(state, f)
        state.count_outside(decision.outside)
        return decision.target

    assert observe(st, fix(1.0005)) is None  # 55 m outside: within the margin
    assert st.outside == 0
    assert observe(st, fix(1.01)) is None and observe(st, fix(1.01)) is None and st.outside == 2
    assert router.observe(st, fix(1.01)).target.ref == "east@1" and st.outside == 2  # deciding changes nothing
    assert observe(st, fix(0.99)) is None and st.outside == 0  # back inside: the count restarts
    assert [observe(st, fix(1.01)) for _ in range(3)][-1].ref == "east@1"
    assert st.outside == 0  # handed off: the count starts again on the new model
    pinned = SessionState(session_id="sess-pinnd", model_ref="west@1", pin="west")
    assert all(observe(pinned, fix(1.5)) is None for _ in range(5))
    with pytest.raises(Exception, match="covers the prior"):
        router.pick(SimpleNamespace(model=None, prior=(5.0, 5.0, 0.0)))
    assert router.pick(SimpleNamespace(model=None, prior=(0.5, 1.5, 0.0))).ref == "east@1"
    with pytest.raises(ValidationFailed, match="prior position or a model pin"):
        router.pick(SimpleNamespace(model=None, prior=None))
