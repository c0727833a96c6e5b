"""Unit tests of service/grpc_api.py's frame count, read from the wire format before a request is parsed."""

from __future__ import annotations

import pytest


def test_frames_are_counted_from_the_wire_format_and_the_count_stops_past_the_limit():
    from google.protobuf.message import DecodeError

    from service.grpc_api import LOCALIZE_FRAMES_FIELD, occurrences_over
    from strm_protos import localizer_pb2 as lpb

    def raw(n: int) -> bytes:
        return lpb.LocalizeRequest(model="west", prior=lpb.Prior(lat=48.0, lon=11.0, accuracy_m=5.0),
                                   frames=[lpb.Frame(data=b"x" * i, sequence=i + 1) for i in range(n)]).SerializeToString()

    for n in (0, 1, 5, 300):
        for limit in (0, 4, 5, 299, 300):
            assert occurrences_over(raw(n), LOCALIZE_FRAMES_FIELD, limit) == (n > limit), (n, limit)
    with pytest.raises(DecodeError):
        occurrences_over(b"\x0a\xff", LOCALIZE_FRAMES_FIELD, 1)  # a length that never ends
