"""What a REST request carries: the JSON bodies, the path and query parameters, and the multipart
frames read into the core's `FrameIn`s."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Annotated, Literal

from fastapi import Path, Query, UploadFile
from pydantic import BaseModel, Field

from model_registry.errors import ValidationFailed
from model_registry.versions import ALIAS_MAX_LENGTH, ALIAS_PATTERN
from service import images
from service.frames import FrameIn, SessionSpec
from service.sessions import SESSION_ID_PATTERN, GmpMode
from service.settings import ServiceSettings

__all__ = ["AliasIn", "AliasName", "GmpPolicyIn", "Latitude", "Longitude", "PriorIn", "SessionId", "SessionIn",
           "VersionRef", "both_or_neither", "read_frames", "read_sequences", "spec_of"]


class PriorIn(BaseModel):
    lat: float = Field(ge=-90, le=90, allow_inf_nan=False)
    lon: float = Field(ge=-180, le=180, allow_inf_nan=False)
    accuracy_m: float = Field(0.0, ge=0, allow_inf_nan=False)


class GmpPolicyIn(BaseModel):
    mode: GmpMode = GmpMode.NEVER
    every_n: int = Field(1, ge=1)
    format: Literal["png", "jpeg"] = images.PNG


class SessionIn(BaseModel):
    prior: PriorIn | None = None
    model: str | None = Field(None, description="pin: name, name@version or name@alias")
    gmp_policy: GmpPolicyIn = Field(default_factory=GmpPolicyIn)
    image_encoding: Literal["jpeg", "png"] | None = None


class AliasIn(BaseModel):
    version: int = Field(ge=1)


def spec_of(body: SessionIn) -> SessionSpec:
    p = body.prior
    return SessionSpec(
        prior=(p.lat, p.lon, p.accuracy_m) if p else None, model=body.model or None, gmp_mode=body.gmp_policy.mode,
        gmp_every_n=body.gmp_policy.every_n, gmp_format=body.gmp_policy.format, image_encoding=body.image_encoding,
    )


SessionId = Annotated[str, Path(pattern=SESSION_ID_PATTERN, description="8-64 characters of [A-Za-z0-9_-]")]
AliasName = Annotated[str, Path(pattern=ALIAS_PATTERN, max_length=ALIAS_MAX_LENGTH,
                                description="a slug of lowercase letters, digits, '-' and '_', not all digits")]
# A delete names what it deletes: a bare name would take whichever version is latest.
VersionRef = Annotated[str, Path(pattern=r"^[^@]+@[^@]+$", description="name@version or name@alias")]
Latitude = Annotated[float, Query(ge=-90, le=90, description="WGS84 degrees")]
Longitude = Annotated[float, Query(ge=-180, le=180, description="WGS84 degrees")]


def both_or_neither(lat: float | None, lon: float | None) -> None:
    if (lat is None) != (lon is None):
        raise ValidationFailed(["give both lat and lon, or neither"], subject="request")


def read_sequences(sequences: Sequence[str], n: int) -> list[int | None]:
    """The client's sequence numbers (optional; one per image, >= 1): resending a frame with a sequence
    the session already answered returns the stored answer instead of processing it again."""
    if not sequences:
        return [None] * n
    seqs: list[int | None] = []
    for x in (x for item in sequences for x in item.split(",") if x.strip()):
        # ASCII digits only: str.isdigit() and int() take "１" (fullwidth) and "²" for digits too
        if not (x.strip().isascii() and x.strip().isdigit()) or not 1 <= int(x) < 1 << 63:
            raise ValidationFailed([f"sequence {x.strip()[:40]!r} is not a whole number >= 1"], subject="request")
        seqs.append(int(x))
    if len(seqs) != n:
        raise ValidationFailed([f"{n} images but {len(seqs)} sequences"], subject="request")
    return seqs


async def read_frames(s: ServiceSettings, files: list[UploadFile], timestamps: list[str], want_gmp: bool,
                      sequences: Sequence[str] = (), prior: tuple[float, float, float] | None = None) -> list[FrameIn]:
    ts = []
    for x in (x for item in timestamps for x in item.split(",") if x.strip()):
        try:
            if not x.strip().isascii():  # float() takes fullwidth and other Unicode digits too
                raise ValueError(x)
            ts.append(float(x))
        except ValueError:
            raise ValidationFailed([f"timestamp {x.strip()[:40]!r} is not a number of seconds"],
                                     subject="request") from None
    if len(ts) != len(files):
        raise ValidationFailed([f"{len(files)} images but {len(ts)} timestamps"], subject="request")
    keys = read_sequences(sequences, len(files))
    if len(files) > s.max_frames_per_request:
        raise ValidationFailed([f"at most {s.max_frames_per_request} images per request"], subject="request")
    frames = []
    for i, (f, t) in enumerate(zip(files, ts)):
        data = await f.read(s.max_frame_bytes + 1)  # the bytes only: the part's filename is never used
        # The client's own number when it gives one, as gRPC echoes Frame.sequence; else the image's
        # position counted from 1 (0 is gRPC's "no number")
        frames.append(FrameIn(data=data, t=t, sequence=keys[i] or i + 1, want_gmp=want_gmp, replay_key=keys[i],
                              prior=prior))
    return frames
