"""The one still statistic (armcapd.still): trailing and centred runs against signals whose
calm and moving samples are known by construction; the guided steps' incremental test is the
same statistic over the whole buffer."""

import numpy as np

from armcapd import config
from armcapd import still
from armcapd.estimate.guided import Samples
from armcapd.units import G

N, NWIN = 200, 10
GTHR, ATHR = 0.1, 0.05 * G      # rad/s, m/s^2


def quiet(n=N):
    gyro = np.zeros((n, 2, 3))
    acc = np.zeros((n, 2, 3))
    acc[..., 2] = G
    return gyro, acc


def true_at(n, *spans):
    m = np.zeros(n, bool)
    for a, b in spans:
        m[a:b] = True
    return m


def test_a_motion_burst_is_not_still_from_its_first_sample_to_a_window_after_its_last():
    gyro, acc = quiet()
    gyro[80:120, 1, 0] = 1.0                      # the forearm turns over samples 80..119
    tr = still.trailing(gyro, acc, NWIN, GTHR, ATHR)
    # the upper arm never moves: still once it has a full window; the forearm's still after
    # the burst is detected NWIN - 1 samples after it began (sample 120)
    assert np.array_equal(tr[:, 0], true_at(N, (NWIN - 1, N)))
    assert np.array_equal(tr[:, 1], true_at(N, (NWIN - 1, 80), (120 + NWIN - 1, N)))
    sh = still.centre_shift(NWIN)
    assert sh == 4
    ce = still.centred(gyro, acc, NWIN, GTHR, ATHR)
    assert np.array_equal(ce[:, 1], true_at(N, (NWIN - 1 - sh, 80 - sh), (120 + NWIN - 1 - sh, N - sh)))
    # one sensor's (n, 3) arrays alone give that sensor's column
    assert np.array_equal(still.trailing(gyro[:, 1], acc[:, 1], NWIN, GTHR, ATHR), tr[:, 1])


def test_gravity_level_is_the_windows_mean_specific_force():
    gyro, acc = quiet()
    acc[100:150, 0, 2] = 1.2 * G                  # 0.2 g too much: 3 such samples of 10 break it
    tr = still.trailing(gyro, acc, NWIN, GTHR, ATHR)
    assert np.array_equal(tr[:, 0], true_at(N, (NWIN - 1, 102), (150 + NWIN - 3, N)))
    # the rest level |f| is the caller's: about 1.2 g, windows of 8 or more such samples pass
    tr = still.trailing(gyro, acc, NWIN, GTHR, ATHR, g_ref=[1.2 * G, G])
    assert np.array_equal(tr[:, 0], true_at(N, (107, 152)))


def test_rates_are_taken_about_the_given_gyro_bias():
    gyro, acc = quiet()
    gyro[:, 0] += [0.3, 0.0, 0.0]                 # sensor 0 reads 0.3 rad/s at rest
    assert not still.trailing(gyro, acc, NWIN, GTHR, ATHR)[:, 0].any()
    bias = np.array([[0.3, 0.0, 0.0], [0.0, 0.0, 0.0]])
    assert np.array_equal(still.trailing(gyro, acc, NWIN, GTHR, ATHR, bias=bias).all(axis=1),
                          true_at(N, (NWIN - 1, N)))


def test_the_guided_steps_test_is_the_statistic_over_the_whole_buffer():
    cfg = config.load_default()
    buf = Samples(cfg)
    rng = np.random.default_rng(3)
    n = 3000
    gyro, acc = quiet(n)
    gyro += rng.normal(0.0, np.radians(1.0), gyro.shape)
    acc += rng.normal(0.0, 0.05, acc.shape)
    gyro[1000:1400, 0, 2] = 0.5
    gyro[2000:2003, 1, 1] = 0.5                    # a twitch shorter than the window
    acc[2500:2600, 1] *= 1.2
    k = 0
    for size in [1, 7, 50, 3, 200] * 40:
        if k >= n:
            break
        buf.add({"seq": k, "n": len(gyro[k:k + size]), "t": np.arange(k, min(k + size, n)) / 1000.0,
                 "gyro": gyro[k:k + size], "acc": acc[k:k + size]})
        k += size
    want = still.trailing(gyro, acc, buf.nwin, buf.gthr, buf.athr).all(axis=1)
    assert np.array_equal(buf.still, want)
    assert want[:1000].sum() == 1000 - (buf.nwin - 1) and not want[1000:1400 + buf.nwin - 1].any()
    # the still after the motion began where it was detected less the window
    det = 1400 + int(np.argmax(buf.still[1400:]))
    assert buf.began(det) == 1400
    # kept samples keep their test; those without their window in the buffer are not known
    buf.keep_from(1500)
    assert np.array_equal(buf.still, want[1500:]) and buf.whole == 0
    buf.set_rest(np.zeros((2, 3)), np.full(2, G))
    assert buf.whole == buf.nwin - 1 and not buf.still[:buf.nwin - 1].any()
    assert np.array_equal(buf.still[buf.nwin - 1:], want[1500 + buf.nwin - 1:])
