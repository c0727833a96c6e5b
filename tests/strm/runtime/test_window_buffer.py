import numpy as np
import pytest

from strm.bundle.errors import InvalidFrame
from strm.runtime import WindowBuffer


def mu(v: float, d: int = 4) -> np.ndarray:
    return np.full(d, v, np.float32)


def test_window_picks_frames_one_interval_apart_from_a_fast_stream():
    buf = WindowBuffer(seq_len=4, interval_s=10.0, latent_dim=4, max_entries=100)
    for i in range(0, 61):  # 1 fps for a minute
        buf.add(float(i), mu(i))
    w = buf.window_at(60.0)
    assert w.times.tolist() == [30.0, 40.0, 50.0, 60.0]
    assert w.mu[:, 0].tolist() == [30.0, 40.0, 50.0, 60.0]
    assert not w.warming and w.fill == 4
    # a frame between intervals still gets its own window
    assert buf.window_at(55.0).times.tolist() == [25.0, 35.0, 45.0, 55.0]
    assert buf.window_at(59.0).times.tolist()[-1] == 59.0


def test_warming_while_history_is_short():
    buf = WindowBuffer(seq_len=4, interval_s=10.0, latent_dim=4)
    buf.add(0.0, mu(0))
    buf.add(10.0, mu(1))
    w = buf.window_at(10.0)
    assert w.warming and w.fill == 2 and w.times.tolist() == [0.0, 10.0]


def test_nearest_within_tolerance_and_jitter():
    buf = WindowBuffer(seq_len=3, interval_s=10.0, latent_dim=4, tolerance_s=2.0)
    for t in (0.8, 11.5, 20.0):
        buf.add(t, mu(t))
    assert buf.window_at(20.0).times.tolist() == [0.8, 11.5, 20.0]
    tight = WindowBuffer(seq_len=3, interval_s=10.0, latent_dim=4, tolerance_s=1.0)
    for t in (0.8, 11.5, 20.0):
        tight.add(t, mu(t))
    # 11.5 is 1.5 s off its target: the run stops there
    assert tight.window_at(20.0).times.tolist() == [20.0]


def test_hole_in_history_cuts_the_window():
    buf = WindowBuffer(seq_len=5, interval_s=1.0, latent_dim=4, tolerance_s=0.4, max_gap_s=100)
    for t in (0, 1, 2, 5, 6):
        buf.add(float(t), mu(t))
    w = buf.window_at(6.0)
    assert w.times.tolist() == [5.0, 6.0] and w.warming


def test_long_gap_resets():
    buf = WindowBuffer(seq_len=4, interval_s=10.0, latent_dim=4)
    for i in range(4):
        assert not buf.add(i * 10.0, mu(i))
    assert buf.add(200.0, mu(9)) is True
    assert len(buf) == 1 and buf.window_at(200.0).warming


def test_out_of_order_duplicates_and_too_old():
    buf = WindowBuffer(seq_len=3, interval_s=10.0, latent_dim=4)
    buf.add(20.0, mu(2))
    buf.add(0.0, mu(0))
    buf.add(10.0, mu(1))
    assert buf.window_at(20.0).times.tolist() == [0.0, 10.0, 20.0]
    buf.add(10.0, mu(7))  # resend replaces, never duplicates
    assert len(buf) == 3 and buf.window_at(20.0).mu[1, 0] == 7
    with pytest.raises(InvalidFrame, match="older than the newest"):
        buf.add(-30.0, mu(0))
    with pytest.raises(InvalidFrame):
        buf.add(float("nan"), mu(0))
    with pytest.raises(ValueError):
        buf.add(30.0, np.zeros(5, np.float32))


def test_memory_is_bounded_whatever_the_frame_rate():
    buf = WindowBuffer(seq_len=24, interval_s=10.0, latent_dim=1000)
    for i in range(30 * 300):  # 30 fps for 5 minutes
        buf.add(i / 30.0, mu(i, 1000))
    assert len(buf) <= buf.max_entries
    assert buf.nbytes <= buf.max_nbytes
    print(f"window buffer: at most {buf.max_nbytes} bytes per session ({buf.max_entries} entries)")
    w = buf.window_at((30 * 300 - 1) / 30.0)
    assert w.fill == 24 and not w.warming
    targets = w.times[-1] - 10.0 * np.arange(23, -1, -1)
    assert np.abs(w.times - targets).max() <= 10.0 / 4


def test_serialisation_round_trip():
    buf = WindowBuffer(seq_len=4, interval_s=2.0, latent_dim=3, tolerance_s=0.5)
    for t in (0.0, 2.0, 4.1):
        buf.add(t, np.array([t, -t, 1], np.float32))
    copy = WindowBuffer.from_bytes(buf.to_bytes())
    a, b = buf.window_at(4.1), copy.window_at(4.1)
    assert a.times.tolist() == b.times.tolist() and np.array_equal(a.mu, b.mu)
    assert copy.tolerance_s == 0.5
    with pytest.raises(ValueError):
        WindowBuffer.from_bytes(buf.to_bytes()[:-3])
    with pytest.raises(ValueError):
        WindowBuffer.from_bytes(b"garbage")


@pytest.mark.parametrize("kind", ["sliding", "slots"])
def test_frames_too_sparse_to_fill_a_window_say_so_and_a_filling_window_does_not(kind):
    from strm.runtime.slots import SlotBuffer

    make = (lambda: WindowBuffer(seq_len=4, interval_s=1.0, latent_dim=4)) if kind == "sliding" else \
        (lambda: SlotBuffer(seq_len=4, interval_s=1.0, latent_dim=4))
    sparse = make()
    for t in (0.0, 10.0, 20.0):  # wider than the 3 s a window bridges: each frame starts afresh
        sparse.add(t, mu(t))
        w = sparse.window_at(t)
        assert w.warming and set(w.times.tolist()) == {t}  # the frame alone (a slots window counts its own slot)
        assert (w.reason == "") == (t == 0.0), w.reason  # a first frame is only filling
    assert "10 s after the previous one" in w.reason and "at most 1.5 s apart" in w.reason
    gappy = make()
    for t in (0.0, 2.0, 4.0):  # within the bridge, but no frame near t - 1 s
        gappy.add(t, mu(t))
    w = gappy.window_at(4.0)
    assert set(w.times.tolist()) == {4.0} and "2 s after the previous one" in w.reason and "frame interval of 1 s" in w.reason
    dense = make()
    for t in range(6):
        dense.add(float(t), mu(t))
        w = dense.window_at(float(t))
        assert w.reason == "" and (t == 0 or len(set(w.times.tolist())) > 1)
    dense.add(9.0, mu(9))  # a pause: the window starts again and says why
    w = dense.window_at(9.0)
    assert set(w.times.tolist()) == {9.0} and "started again" in w.reason
