"""The bundle manifest: how to feed a bundle's graphs and how to read their outputs.

A bundle is `manifest.json` + `encoder.onnx` + `head.onnx` + `decoder.onnx` (+ `prefix.onnx` and
`step.onnx` for a slots-mode head), optionally a latent map (`latent_map.npz`) and a preview image,
and must be usable from its manifest alone. This module is torch-free; `model_registry` builds on it.
"""

from __future__ import annotations

import hashlib
import re
from datetime import UTC, datetime
from pathlib import Path
from typing import Final, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

MANIFEST_NAME = "manifest.json"
GRAPH_FILES = {"encoder": "encoder.onnx", "head": "head.onnx", "decoder": "decoder.onnx"}
# head_mode "slots": the head split for streaming (slots -> cache once per interval; newest + cache per frame)
STEP_GRAPH_FILES = {"prefix": "prefix.onnx", "step": "step.onnx"}
# A bundle with a place descriptor (manifest.place): frames -> descriptors trained for place recognition
PLACE_GRAPH_FILES = {"place": "place.onnx"}
SCHEMA_VERSION: Final = 1
_SLUG = re.compile(r"^[a-z0-9][a-z0-9-]{0,62}$")


def cache_input_names(entries: int) -> list[str]:
    """step.onnx's inputs after mu and offset: one per entry of the prefix's cache (its axis 0)."""
    return [f"cache_{i}" for i in range(entries)]


class BBox(BaseModel):
    """A WGS84 box. Crossing the antimeridian is not supported: split such a region in two."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    min_lat: float = Field(ge=-90, le=90, description="southern edge, degrees WGS84")
    min_lon: float = Field(ge=-180, le=180, description="western edge, degrees WGS84")
    max_lat: float = Field(ge=-90, le=90, description="northern edge, degrees WGS84")
    max_lon: float = Field(ge=-180, le=180, description="eastern edge, degrees WGS84")

    @model_validator(mode="after")
    def _ordered(self) -> BBox:
        if not self.min_lat < self.max_lat:
            raise ValueError(f"min_lat ({self.min_lat}) must be < max_lat ({self.max_lat})")
        if not self.min_lon < self.max_lon:
            raise ValueError(
                f"min_lon ({self.min_lon}) must be < max_lon ({self.max_lon}); "
                "boxes across the antimeridian are not supported"
            )
        return self

    def contains(self, lat: float, lon: float) -> bool:
        return self.min_lat <= lat <= self.max_lat and self.min_lon <= lon <= self.max_lon

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.min_lat, self.min_lon, self.max_lat, self.max_lon)


class ImageSpec(BaseModel):
    """How a frame becomes the encoder's input tensor: resize to (height, width), RGB,
    multiply by `scale`, lay out as NCHW float32."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    height: int = Field(gt=0, le=4096)
    width: int = Field(gt=0, le=4096)
    channels: Literal[3] = 3
    color_order: Literal["RGB"] = "RGB"
    layout: Literal["NCHW"] = "NCHW"
    dtype: Literal["float32"] = "float32"
    scale: float = Field(default=1.0 / 255.0, gt=0, description="uint8 pixel value x scale = tensor value")


class GMPSpec(ImageSpec):
    """The decoder's output image, in [0, 1] after dividing the uint8 image by 255."""

    meters_per_pixel: float = Field(gt=0, description="ground size of one GMP pixel")


class BundleMetrics(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    auc: float | None = Field(default=None, ge=0, le=1, description="area under the error CDF up to auc_t_max_m")
    auc_t_max_m: float | None = Field(default=None, gt=0, description="T_max of the AUC, metres")
    median_m: float | None = Field(default=None, ge=0, description="median position error on the test drives, metres")
    test_drives: list[str] = Field(default_factory=list, description="ids of the drives the metrics come from")


class MapSettings(BaseModel):
    """How the runtime refines a head fix with the latent map (see strm.runtime.latent_map)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    refine: bool = Field(default=True, description="False: the map does not refine the head's fixes (it refined the "
                                                  "validation drive worse than the head alone) and only seeds the tracker")
    descriptor: Literal["mu", "thumbnail", "place"] = Field(
        default="mu", description="what a mapped frame is looked up by: the encoder's mu, a grey thumbnail of the "
                                  "frame below its top quarter (strm.runtime.thumbnail), or the bundle's place "
                                  "descriptor (place.onnx, trained for place recognition: strm.models.place)")
    k: int = Field(default=4, ge=1, le=64, description="matches averaged into the refined fix")
    temperature: float = Field(default=0.02, gt=0, description="softmax temperature over the matches' cosine similarity")
    gate_factor: float = Field(default=3.0, gt=0, description="search radius = gate_factor x the head's reported radius")
    min_gate_m: float = Field(default=5.0, gt=0, description="the search radius is never below this, metres")
    radius_scale: float = Field(
        default=1.0, gt=0,
        description="multiplies the matches' spread into the reported radius; fitted on a validation drive left "
                    "out of the map so that about 68 % of fixes lie within it",
    )
    confident_similarity: float | None = Field(
        default=None, ge=-1.0, le=1.0,
        description="a fix whose best match is at least this similar (cosine) reports radius_scale x the spread, "
                    "any other unsure_radius_scale x the spread; fitted with both scales on the validation drive, "
                    "where a look-alike place and the right one differ more in how alike they look than in how far "
                    "apart the matches lie. None: one scale for every fix",
    )
    unsure_radius_scale: float | None = Field(default=None, gt=0,
                                              description="the radius scale of a fix below confident_similarity")
    radius_similarity_slope: float | None = Field(
        default=None, ge=0, le=200,
        description="the radius scale grows as the best match looks less alike: radius_scale x "
                    "exp(slope x (1 - similarity)) x the spread; chosen with radius_scale by how well it covers "
                    "calibration days it was not fitted on. None: the scale does not follow the similarity "
                    "(or follows it in two steps, confident_similarity)",
    )
    agree_speed_mps: float | None = Field(
        default=None, gt=0, le=10_000,
        description="the radius follows whether consecutive fixes of a stream agree: a refined fix whose jump rate "
                    "(metres from the stream's previous served fix over the seconds since it) is at most this many "
                    "m/s reports radius_scale x the spread, any other (the stream's first fix, one whose previous "
                    "fix is more than 3 frame intervals old, one that jumps faster) jump_radius_scale x the spread "
                    "(x exp(radius_similarity_slope x (1 - similarity)) where that is given too). A look-alike "
                    "place's lookup rarely continues along the route; the right place's consecutive fixes agree. "
                    "Fitted with jump_radius_scale by how well it covers calibration days it was not fitted on. "
                    "None: the radius does not read the stream",
    )
    jump_radius_scale: float | None = Field(
        default=None, gt=0,
        description="the radius scale of a refined fix that does not agree with the stream's previous fix "
                    "(agree_speed_mps); given with it or not at all",
    )

    steady_radius_scale: float | None = Field(
        default=None, gt=0,
        description="the radius follows how far a stream's fixes stray from a steady course: a refined fix reports "
                    "steady_radius_scale x hypot(0.1 m, wobble) (x hypot with the spread too where "
                    "steady_reads_spread), its wobble the root of an exponentially weighted mean square (weight "
                    "steady_decay on the newest) of each served fix's distance from where the two before it, held at "
                    "their velocity, put it; a fix whose wobble is unknown (a stream's first two fixes, or after a "
                    "gap of more than 3 frame intervals) reports radius_scale x the spread. With "
                    "radius_similarity_slope, both grow by exp(slope x (1 - similarity)): the course shows a "
                    "day's error along the right street, the similarity a look-alike street whose lookups "
                    "continue along the route. Fitted by how well it covers calibration days it was not fitted "
                    "on. None: the radius does not read the course",
    )
    steady_decay: float | None = Field(default=None, gt=0, le=1,
                                       description="the newest fix's weight in the wobble's mean square "
                                                   "(steady_radius_scale); given with it or not at all")
    steady_reads_spread: bool = Field(default=False,
                                      description="the steady radius also reads the matches' spread "
                                                  "(steady_radius_scale)")

    @property
    def reads_course(self) -> bool:
        """Whether a refined fix's radius reads its stream's course (steady_radius_scale)."""
        return self.steady_radius_scale is not None and self.steady_decay is not None

    @model_validator(mode="after")
    def _one_radius_model(self) -> MapSettings:
        if (self.steady_radius_scale is None) != (self.steady_decay is None):
            raise ValueError("steady_radius_scale and steady_decay make one radius model: give both or neither")
        if self.steady_radius_scale is not None and any(
                v is not None for v in (self.confident_similarity, self.agree_speed_mps)):
            raise ValueError("steady_radius_scale is a radius model of its own: give it without confident_similarity "
                             "or agree_speed_mps (it may grow by radius_similarity_slope)")
        if self.radius_similarity_slope is not None and self.confident_similarity is not None:
            raise ValueError("radius_similarity_slope and confident_similarity are two radius models: give one")
        if (self.agree_speed_mps is None) != (self.jump_radius_scale is None):
            raise ValueError("agree_speed_mps and jump_radius_scale make one radius model: give both or neither")
        if self.agree_speed_mps is not None and self.confident_similarity is not None:
            raise ValueError("agree_speed_mps and confident_similarity are two radius models: give one (the "
                             "agreement model may grow its jumping fixes' scale by radius_similarity_slope)")
        return self


class LatentMapSpec(MapSettings):
    """The bundle's latent map: the region's training frames as (encoder mu, RTK position),
    searched near the head's fix to refine it, and the settings it is searched with."""

    file: str = Field(default="latent_map.npz",
                      description="npz in the bundle: descriptors (N, D) float16, lat, lon (N,), optionally heading (N,)")
    frames: int = Field(gt=0, description="N, the number of mapped frames")
    calibration: dict = Field(default_factory=dict, description="how the settings were fitted, with the errors seen")

    @property
    def settings(self) -> MapSettings:
        return MapSettings(**self.model_dump(include=set(MapSettings.model_fields)))


class CameraModel(BaseModel):
    """Intrinsics and mounting of the first-person camera (a drive's `camera.json`, a bundle's
    `camera`); the geometry is in strm.runtime.camera.

    What a gimbal or flight log gives is nominal: the tracker estimates the true height, pitch,
    roll and the offset of the camera's heading from the direction of travel within the stated
    errors. The lens is OpenCV's: pinhole with Brown-Conrady distortion (k1, k2, p1, p2, k3 on
    normalised coordinates), the principal point at (width / 2, height x cy_frac)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    width: int = Field(gt=0, le=8192, description="image width the intrinsics refer to, pixels")
    height: int = Field(gt=0, le=8192, description="image height, pixels")
    hfov_deg: float = Field(gt=1, lt=179, description="horizontal field of view, degrees (of the undistorted pinhole)")
    cy_frac: float = Field(default=0.5, gt=0, lt=1, description="principal point row / height")
    k1: float = Field(default=0.0, ge=-5, le=5, description="radial distortion (OpenCV)")
    k2: float = Field(default=0.0, ge=-5, le=5)
    p1: float = Field(default=0.0, ge=-1, le=1, description="tangential distortion (OpenCV)")
    p2: float = Field(default=0.0, ge=-1, le=1)
    k3: float = Field(default=0.0, ge=-5, le=5)
    height_m: float = Field(gt=0, le=1000, description="lens height above the ground, metres (nominal)")
    height_error_m: float = Field(default=0.0, ge=0, le=500,
                                  description="how far the true height above the ground may be from height_m: a "
                                              "barometric error, the flight's altitude changes and, for a flight at "
                                              "constant altitude, the relief under it")
    pitch_deg: float = Field(ge=-10, le=90, description="downward tilt of the optical axis from the horizontal")
    pitch_range_deg: tuple[float, float] | None = Field(
        default=None, description="(min, max) pitch seen over the recordings, when it varies between them")
    roll_deg: float = Field(default=0.0, ge=-45, le=45, description="rotation about the optical axis, positive "
                                                                    "when the image's right side goes down")
    attitude_error_deg: float = Field(default=0.0, ge=0, le=30,
                                      description="how far pitch and roll may be from pitch_deg (pitch_range_deg) "
                                                  "and roll_deg: the mount's and the gimbal's error")
    yaw_offset_deg: float = Field(default=0.0, ge=-180, le=180,
                                  description="the camera's heading minus the direction of travel (0: looking "
                                              "ahead), nominal")
    yaw_offset_error_deg: float = Field(default=30.0, ge=0, le=180,
                                        description="how far the true offset may be from yaw_offset_deg (a drone's "
                                                    "crab in wind, a mount's error)")

    @property
    def focal_px(self) -> float:
        import math

        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def distortion(self) -> tuple[float, float, float, float, float]:
        """OpenCV's distCoeffs order."""
        return (self.k1, self.k2, self.p1, self.p2, self.k3)

    def scaled_to(self, width: int, height: int) -> CameraModel:
        """The same camera for frames resized to (width, height); the field of view is kept."""
        if width * self.height != height * self.width:
            raise ValueError(f"resizing {self.width}x{self.height} to {width}x{height} changes the aspect ratio")
        return self.model_copy(update={"width": int(width), "height": int(height)})

    @property
    def pitch_bounds(self) -> tuple[float, float]:
        return self.pitch_range_deg or (self.pitch_deg, self.pitch_deg)


class GroundMapSpec(BaseModel):
    """The bundle's ground map: the region's satellite image, grey, north-up on the azimuthal
    equidistant projection about (centre_lat, centre_lon) (strm.runtime.ground_map)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    file: str = Field(default="ground_map.npz", description="npz in the bundle: image (height, width) uint8")
    centre_lat: float = Field(ge=-90, le=90)
    centre_lon: float = Field(ge=-180, le=180)
    res_m: float = Field(gt=0, le=100, description="metres per pixel")
    x0: float = Field(description="local metres (east) of the image's left edge")
    y0: float = Field(description="local metres (north) of the image's top edge")
    width: int = Field(gt=0, le=20000)
    height: int = Field(gt=0, le=20000)
    lcn_sigma_m: float = Field(default=1.5, gt=0, description="neighbourhood of the local contrast normalisation")


class PlaceSpec(BaseModel):
    """The bundle's place descriptor: place.onnx, fpp (N, 3, H, W) in [0, 1] -> descriptor (N, dim),
    unit length, trained for place recognition (strm.models.place)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    file: Literal["place.onnx"] = "place.onnx"
    dim: int = Field(gt=0, le=4096)
    training: dict = Field(default_factory=dict, description="what it was trained on and its validation recall")


class TerrainSpec(BaseModel):
    """The ground's heights under the ground map (a DEM given to `strm export --dem`, in any CRS,
    resampled onto the ground map's local metres); the tracker meets each ray with them."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    file: str = Field(default="terrain.npz", description="npz in the bundle: height (height, width) float32, metres")
    res_m: float = Field(gt=0, le=100, description="metres per cell")
    x0: float = Field(description="local metres (east) of the grid's left edge, in the ground map's frame")
    y0: float = Field(description="local metres (north) of the grid's top edge")
    width: int = Field(gt=0, le=20000)
    height: int = Field(gt=0, le=20000)
    min_m: float = Field(description="the lowest height, metres")
    max_m: float = Field(description="the highest height, metres")
    source: str = Field(default="", description="the DEM it was made from, and its CRS")


class TrackerSettings(BaseModel):
    """The runtime's particle filter over the camera's pose (position, heading, pitch, roll,
    altitude) and velocity, measured by registering each frame against the ground map
    (strm.runtime.tracker)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    particles: int = Field(default=500, ge=16, le=20000)
    likelihood_gain: float = Field(default=25.0, ge=0, description="log-likelihood per unit of frame/map correlation "
                                                                   "(0: the ground is not weighed, only searched)")
    heading_noise_deg: float = Field(default=5.0, ge=0, description="heading random walk, degrees per sqrt(s)")
    turn_share: float = Field(default=0.3, ge=0, le=1, description="share of particles that may manoeuvre: turn "
                                                                   "sharply, brake or speed up")
    turn_noise_deg: float = Field(default=35.0, ge=0, description="their heading random walk, degrees per sqrt(s)")
    position_noise_m: float = Field(default=0.5, ge=0, description="metres per sqrt(s) beyond the motion")
    speed_noise_mps: float = Field(default=0.7, ge=0, description="velocity random walk, m/s per sqrt(s)")
    manoeuvre_speed_noise_mps: float = Field(default=3.0, ge=0, description="... of the particles that may turn sharply")
    max_speed_mps: float = Field(default=30.0, gt=0, description="no faster than this (cars and drones: 30 m/s)")
    pitch_noise_deg: float = Field(default=0.3, ge=0, description="pitch and roll random walk, degrees per sqrt(s)")
    height_noise_m: float = Field(default=0.3, ge=0, description="altitude random walk, metres per sqrt(s)")
    injected: int = Field(default=20, ge=0, description="particles replaced each frame by the best searched proposals")
    proposals: int = Field(default=2, ge=0, description="latent-map matches searched around per frame")
    proposals_lost: int = Field(default=8, ge=0, description="... while lost, with a wider heading search")
    appearance_gain: float = Field(default=0.0, ge=0, description="log-likelihood per unit of the frame's "
                                   "descriptor similarity to the mapped frames near a particle (sequence matching over "
                                   "the latent map, strm.runtime.tracker.AppearanceGrid); 0: the ground alone")
    appearance_radius_m: float = Field(default=6.0, gt=0, description="... near: within this distance")
    odometry_gain: float = Field(default=0.0, ge=0, description="log-likelihood per unit of agreement between the "
                                 "frame's road and the last frame's, moved by a particle's own motion (ground-plane "
                                 "odometry for a street-level camera, strm.runtime.odometry); 0: off")
    global_search: bool = Field(default=True, description="while lost, search the whole ground map for the frame "
                                                          "(coarse-to-fine correlation over positions and headings)")
    search_headings: int = Field(default=36, ge=4, le=360, description="headings the global search tries")
    search_res_m: float = Field(default=2.0, gt=0, le=20, description="cell of the global search's coarse grid")
    search_candidates: int = Field(default=12, ge=1, le=256, description="places the global search hands on")
    recheck_every: int = Field(default=5, ge=0, description="frames between global searches while tracking, for "
                                                             "a better place elsewhere (0: never)")
    found_after: int = Field(default=3, ge=1, description="frames the fix must follow its motion, fitting the map, "
                                                          "before it counts as found")
    consistency_m: float = Field(default=4.0, gt=0, description="how far a fix may land from where the last one "
                                                                "moved to, and still follow it")
    lost_score: float = Field(default=0.1, description="below this correlation the filter counts as lost")
    lost_drop: float = Field(default=0.5, ge=0, le=1, description="... or below this share of its recent typical "
                                                                  "correlation while tracking")
    search_m: float = Field(default=6.0, gt=0, description="half-width of the position search around a proposal")
    search_step_m: float = Field(default=2.0, gt=0)
    max_range_m: float = Field(default=60.0, gt=0, description="ground points further from the camera are not compared")
    sample_step_px: int = Field(default=2, ge=1, le=64, description="pixel grid of the compared points")
    lcn_sigma_px: float = Field(default=1.5, gt=0, description="local contrast neighbourhood in the frame, pixels")
    cluster_m: float = Field(default=5.0, gt=0, description="cell size of the mode search for the fix")
    max_gap_s: float = Field(default=30.0, gt=0, description="a longer pause starts the filter afresh")
    radius_scale: float = Field(default=1.0, gt=0, description="multiplies the cluster's spread into the reported "
                                                               "radius; fitted on a validation drive")
    radius_floor_m: float = Field(default=0.3, gt=0, description="the smallest unscaled radius; fitted with "
                                                                 "radius_scale, so that 95 % of fixes lie within twice it")
    lost_radius_m: float = Field(default=25.0, gt=0, description="the smallest radius reported while lost")


# What a training configuration may fix of the pipeline behind the served fix (strm tune searches them
# as tracker.NAME and map.NAME, best.json carries them under "serving", training stores them with the
# checkpoint); strm export keeps them and fits only the rest on the validation drive.
SERVING_FIELDS = {
    "tracker": frozenset(TrackerSettings.model_fields) - {"radius_scale", "radius_floor_m"},
    "map": frozenset({"descriptor", "k", "temperature", "gate_factor", "min_gate_m", "refine"}),
}


def serving_settings(doc: object, where: str = "serving") -> dict[str, dict]:
    """{"tracker": {...}, "map": {...}} (either may be left out), each checked against TrackerSettings and
    MapSettings; a ValueError names the entry."""
    if not isinstance(doc, dict) or sorted(set(doc) - set(SERVING_FIELDS)):
        raise ValueError(f"{where}: wants an object with 'tracker' and/or 'map' objects, got {doc!r}")
    out = {}
    for part, model in (("tracker", TrackerSettings), ("map", MapSettings)):
        fields = doc.get(part) or {}
        if not isinstance(fields, dict):
            raise ValueError(f"{where}.{part}: wants an object, got {fields!r}")
        unknown = sorted(set(fields) - SERVING_FIELDS[part])
        if unknown:
            raise ValueError(f"{where}.{part}: unknown or fitted field(s) {unknown}; allowed: {sorted(SERVING_FIELDS[part])}")
        try:
            model(**fields)
        except ValidationError as exc:
            reasons = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
            raise ValueError(f"{where}.{part}: {reasons}") from None
        if fields:
            out[part] = dict(fields)
    return out


class TrackerSpec(TrackerSettings):
    """The bundle's tracker: its settings and how they were fitted."""

    calibration: dict = Field(default_factory=dict, description="the validation drive(s), and the errors seen there "
                                                                "with and without the tracker")


class BundleManifest(BaseModel):
    """manifest.json of a bundle. `files` maps each file name to its sha256 hex digest."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    schema_version: Literal[1] = SCHEMA_VERSION
    name: str = Field(description="region slug: lowercase letters, digits and '-', at most 63 characters")
    version: int = Field(ge=1, description="monotonic per name; (name, version) is immutable once registered")
    arch: Literal["transformer", "rnn"]
    region_bbox: BBox = Field(description="where the model is served; the registry indexes this box")
    norm_bbox: BBox = Field(description="the box that maps lat/lon to the head's normalised [0, 1]^2 coordinates")
    fpp: ImageSpec = Field(description="the encoder's input frame")
    gmp: GMPSpec = Field(description="the decoder's output satellite view")
    seq_len: int = Field(gt=0, le=1024, description="the head's longest window, in frames")
    head_mode: Literal["sliding", "slots"] = Field(
        default="sliding",
        description="sliding: a frame's window is the frames nearest t - k x interval (head.onnx per frame); slots: "
                    "the frames on a fixed grid, then the frame itself with its offset (head.onnx takes `offsets`, "
                    "and prefix.onnx / step.onnx stream it at one token per frame)")
    cache_entries: int | None = Field(
        default=None, ge=1, le=1024,
        description="slots: N, the entries along axis 0 of prefix.onnx's cache (a transformer's keys and values "
                    "per layer, or the RNN's states); step.onnx takes them as the inputs cache_0 .. cache_{N-1}")
    step_token_cache: bool = Field(
        default=False,
        description="slots: step.onnx also outputs token_cache, what its token adds to the cache (a transformer's "
                    "keys and values per layer, (N, B, h, 1, d/h), appended on the slot axis; the RNN's state after "
                    "it, which replaces the cache), so that a prefix built ahead of the grid's advance can be extended by the new slot")
    frame_interval_s: float = Field(gt=0, description="time between the frames of a window, seconds")
    latent_dim: int = Field(gt=0, description="D, the width of mu and latent")
    with_recon: bool = Field(default=True, description="False: the decoder graph is a stub yielding an empty batch")
    accuracy_scale: float = Field(
        default=1.0, gt=0,
        description="multiplies the accuracy head's radius; fitted on validation data so that about 68 % of fixes "
                    "lie within the reported radius",
    )
    latent_map: LatentMapSpec | None = Field(
        default=None, description="present when the bundle carries a latent map that refines the head's fixes")
    camera: CameraModel | None = Field(default=None, description="the camera the training drives were recorded with")
    ground_map: GroundMapSpec | None = Field(
        default=None, description="present when the bundle carries the region's image for the tracker")
    tracker: TrackerSpec | None = Field(
        default=None, description="present when fixes are tracked over the ground map (needs camera and ground_map)")
    terrain: TerrainSpec | None = Field(
        default=None, description="the ground's heights for the tracker; absent: flat ground at height 0")
    place: PlaceSpec | None = Field(
        default=None, description="a place descriptor (place.onnx) the latent map may look frames up by")
    config: dict = Field(default_factory=dict, description="the STRMConfig the graphs were exported from")
    metrics: BundleMetrics = Field(default_factory=BundleMetrics)
    created_at: datetime = Field(default_factory=lambda: datetime.now(UTC), description="export time, ISO 8601")
    files: dict[str, str] = Field(description="file name -> sha256 hex")

    @field_validator("name")
    @classmethod
    def _slug(cls, value: str) -> str:
        if not _SLUG.match(value):
            raise ValueError(f"name {value!r} must be a slug: lowercase letters, digits and '-'")
        return value

    @field_validator("files")
    @classmethod
    def _graphs_listed(cls, files: dict[str, str]) -> dict[str, str]:
        missing = [f for f in GRAPH_FILES.values() if f not in files]
        if missing:
            raise ValueError(f"files must list {missing}")
        for fname, digest in files.items():
            if "/" in fname or "\\" in fname or fname.startswith("."):
                raise ValueError(f"file name {fname!r} must be a plain name")
            if not re.fullmatch(r"[0-9a-f]{64}", digest):
                raise ValueError(f"sha256 of {fname!r} is not 64 hex digits")
        return files

    @model_validator(mode="after")
    def _maps_listed(self) -> BundleManifest:
        for name, spec in (("latent_map", self.latent_map), ("ground_map", self.ground_map), ("terrain", self.terrain)):
            if spec is not None and spec.file not in self.files:
                raise ValueError(f"{name}.file {spec.file!r} must be listed in files")
        if self.head_mode == "slots":
            missing = [f for f in STEP_GRAPH_FILES.values() if f not in self.files]
            if missing:
                raise ValueError(f"a slots-mode head needs {missing} listed in files")
            if self.cache_entries is None:
                raise ValueError("a slots-mode head needs cache_entries, the inputs its step graph takes")
        if self.tracker is not None and (self.camera is None or self.ground_map is None):
            raise ValueError("a tracker needs the bundle's camera and ground_map")
        if self.terrain is not None and self.ground_map is None:
            raise ValueError("terrain needs the ground_map whose frame it is on")
        if self.place is not None and self.place.file not in self.files:
            raise ValueError(f"place.file {self.place.file!r} must be listed in files")
        if self.latent_map is not None and self.latent_map.descriptor == "place" and self.place is None:
            raise ValueError("a latent map looked up by the place descriptor needs the bundle's place graph")
        return self

    @property
    def ref(self) -> str:
        return f"{self.name}@{self.version}"


def stored_manifest(text: str | bytes) -> BundleManifest:
    """A manifest as a registry holds it. One stored before non-finite numbers were refused may carry
    an infinity (1e400) or a NaN: it is read with each clamped to the largest finite float (NaN to 0),
    so that the registry still lists it (and JSON can carry it), while no upload can store one now."""
    try:
        return BundleManifest.model_validate_json(text)
    except ValidationError:
        import json
        import math
        import sys

        def finite(v):
            if isinstance(v, float) and not math.isfinite(v):
                return 0.0 if math.isnan(v) else math.copysign(sys.float_info.max, v)
            if isinstance(v, dict):
                return {k: finite(x) for k, x in v.items()}
            if isinstance(v, list):
                return [finite(x) for x in v]
            return v

        return BundleManifest.model_validate(finite(json.loads(text)))


def bundle_graphs(m: BundleManifest) -> dict[str, str]:
    """The ONNX graphs a bundle with this manifest carries: key -> file name."""
    return {**GRAPH_FILES, **(STEP_GRAPH_FILES if m.head_mode == "slots" else {}),
            **(PLACE_GRAPH_FILES if m.place is not None else {})}


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def read_manifest(bundle_dir: str | Path) -> BundleManifest:
    path = Path(bundle_dir) / MANIFEST_NAME
    return BundleManifest.model_validate_json(path.read_bytes())


def write_manifest(bundle_dir: Path, manifest: BundleManifest) -> Path:
    path = Path(bundle_dir) / MANIFEST_NAME
    path.write_text(manifest.model_dump_json(indent=2) + "\n")
    return path

