"""World and drive presets. campus/downtown follow the paper's scale; tiny is for tests."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Preset:
    name: str
    extent_m: float  # side of the square area the drives cover (diagonal = extent * sqrt 2)
    margin_m: float  # world beyond the driven area, so 64 m GMP crops (even heading-up) stay inside
    block_m: float  # street grid spacing
    street_w_m: float
    speed_mps: float
    m_per_px: float  # resolution of the world raster and of the GeoTIFF
    camera_h_m: float  # camera height above ground
    building_h_m: tuple[float, float]
    view_range_m: float  # render distance; beyond it the haze is total
    duration_s: float  # default drive length
    fps: float  # default video frame rate
    rtk_hz: float
    pedestrians: int
    vehicles: int
    parked: int = 0  # cars parked along the kerbs, placed anew every day
    lateral_sigma_m: float = 0.0  # day-to-day offset of the driven line from the lane's centre
    # What real streets have and a real map shows (strm.sim.world.street_detail): lane and kerb lines,
    # crosswalks, stop lines, manholes, street furniture, shop fronts and signs, facades of their own.
    street_detail: bool = False


PRESETS: dict[str, Preset] = {
    # ~170 m diagonal, robot at 0.66 m/s on campus paths.
    "campus": Preset("campus", extent_m=120.0, margin_m=48.0, block_m=30.0, street_w_m=6.0,
                     speed_mps=0.66, m_per_px=0.25, camera_h_m=1.2, building_h_m=(6.0, 20.0),
                     view_range_m=90.0, duration_s=900.0, fps=2.0, rtk_hz=5.0, pedestrians=40, vehicles=4,
                     parked=16, lateral_sigma_m=0.5),
    # ~1.3 km diagonal, car at 3.6 m/s downtown.
    "downtown": Preset("downtown", extent_m=920.0, margin_m=48.0, block_m=80.0, street_w_m=14.0,
                       speed_mps=3.6, m_per_px=0.5, camera_h_m=1.5, building_h_m=(10.0, 45.0),
                       view_range_m=160.0, duration_s=1800.0, fps=2.0, rtk_hz=5.0, pedestrians=300,
                       vehicles=150, parked=200, lateral_sigma_m=1.0, street_detail=True),
    # A few blocks; five-minute drives (long enough for 24 x 10 s windows). Tests shorten them.
    "tiny": Preset("tiny", extent_m=60.0, margin_m=48.0, block_m=20.0, street_w_m=5.0,
                   speed_mps=1.5, m_per_px=0.5, camera_h_m=1.4, building_h_m=(5.0, 16.0),
                   view_range_m=70.0, duration_s=300.0, fps=2.0, rtk_hz=5.0, pedestrians=10, vehicles=2,
                   parked=4, lateral_sigma_m=0.4),
}
