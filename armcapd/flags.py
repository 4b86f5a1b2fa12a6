"""Per-sample flag bits, shared by fusion, the estimator, POSE.csv and the pose stream.

Fusion sets the part bits per sensor (an (n, 2) uint16 array, sensor 0 = upper arm); the
estimator ORs both sensors' part bits into the pose's flags and adds its own.
"""

# parts (fusion), per sensor
ACC_LOW_SAT = 1 << 0     # a low-range accelerometer axis beyond its range: high part used
ACC_HIGH_SAT = 1 << 1    # a high-range accelerometer axis saturated: data invalid
GYRO_LOW_SAT = 1 << 2    # a low-range gyroscope axis beyond its range: high part used
GYRO_HIGH_SAT = 1 << 3   # a high-range gyroscope axis saturated: data invalid

# pose (estimator)
NO_TARE = 1 << 4         # no tare yet (or the tare was lost): pose values are nan
IN_TARE = 1 << 5         # the tare's averaging window is under way
STILL = 1 << 6           # the arm is still (velocity held at zero)
RETARE = 1 << 7          # a re-tare (tilt, velocity) was applied at this sample
GAP = 1 << 8             # samples were missing before this one (integrated over the real duration)
HEADING_FALLBACK = 1 << 9  # elbow axis near vertical at the tare: the paper's heading rule was used
INVALID = 1 << 10        # a high-range part saturated: the pose is not to be trusted
RECONNECTED = 1 << 11    # the device was reopened: a re-tare is required
PROVISIONAL = 1 << 12    # the position will still be revised: a later `motion` message carries
#                          this sample's corrected one (set from the first row of motion after the
#                          tare, cleared in the still whose motion's correction has been applied)

# parts (the reconstruction after fusion, armcapd.reconstruct), per sensor; kept apart from the
# pose bits above so that bits 12-14 stay free for the estimator
RECONSTRUCTED = 1 << 15  # a part was beyond its range: its values here are reconstructed (the
                         # sample's *_HIGH_SAT bit cleared), or carry the clip's catch-up

SATURATION_INVALID = ACC_HIGH_SAT | GYRO_HIGH_SAT

NAMES = {v: k for k, v in dict(globals()).items() if k.isupper() and isinstance(v, int)
         and k != "SATURATION_INVALID" and v & (v - 1) == 0}


def describe(mask: int) -> list[str]:
    """The names of the bits set in ``mask``."""
    return [name for bit, name in sorted(NAMES.items()) if mask & bit]
