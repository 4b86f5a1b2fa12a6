"""The synthetic rig: a kinematic two-link arm, a sensor model and the 16-bit converter.

``synthesize(scenario, seed)`` -> :class:`Session` (counts, config, ground truth, info);
``played_again(session)`` its repeats' counts
(the parts' drift walking on); ``write_session(session, outdir)`` writes the dump, its config and the truth; ``SCENARIOS``
maps each scenario's name to a one-line description. Modules: :mod:`.motion` (smooth signals),
:mod:`.arm` (kinematics and frames), :mod:`.sensors` (part and converter model, magnitudes),
:mod:`.scenarios` (mounts, the protocol, the throws), :mod:`.session`.
"""

from .scenarios import SCENARIOS
from .session import TRUTH_KEYS, Session, UnknownScenario, played_again, synthesize, write_session

__all__ = ["SCENARIOS", "TRUTH_KEYS", "Session", "UnknownScenario", "played_again", "synthesize",
           "write_session"]
