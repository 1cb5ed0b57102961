"""The dataset schema: the names a cap_torch recording is written and read by.

The LeRobot feature keys every recording has (:data:`REQUIRED_FEATURES`), the affordance and
category names in index order, and the values that stand for an unmeasured outcome or a category
not given. The simulator writes datasets under these names and every learner reads them by
these names; each feature's dtype and shape are in :func:`cap_torch.data.lerobot_features`, the
optional object properties in :data:`cap_torch.sim.objects.PROPERTY_FEATURES`. The names are
public API: renaming one breaks recorded datasets.
"""

from __future__ import annotations

#: The seed's seven object categories (its table 3), in index order.
CATEGORIES: tuple[str, ...] = ("box", "cabinet", "chair", "door", "shelf", "table", "ground")

#: The six affordances in index order; the first three are measured by experiments.
AFFORDANCES: tuple[str, ...] = (
    "traversable",
    "movable",
    "supportive",
    "magnetic",
    "lockable",
    "flammable",
)
BASE_AFFORDANCES: tuple[str, ...] = AFFORDANCES[:3]
NEW_AFFORDANCES: tuple[str, ...] = AFFORDANCES[3:]

#: Value stored in ``affordance`` where an experiment gave no outcome for a frame.
UNKNOWN_AFFORDANCE = -1.0
#: Value stored in ``category`` where the frame's episode is weakly labelled.
UNKNOWN_CATEGORY = -1

IMAGE = "observation.images.front"
#: The optional second camera, one of two: fixed low on the bumper, looking at the floor just
#: ahead (``sim.bumper``), or the oracle turned to the approached object's foot (``sim.fovea``,
#: a reference only). A model trained on a recording with one takes both views side by side.
BUMPER = "observation.images.bumper"
FOVEA = "observation.images.fovea"
#: The cameras a dataset may hold, in the order the model takes them side by side.
CAMERAS: tuple[str, ...] = (IMAGE, BUMPER, FOVEA)
#: What each camera is, for the cards: where it is mounted and how it is aimed.
CAMERA_MOUNTS = {
    IMAGE: "on the chassis' front edge at `sim.camera_height` (1.2 m), pitched `sim.camera_pitch_deg` down",
    BUMPER: "fixed on the chassis' front face 0.3 m above the floor, pitched 30 degrees down, a 70-degree vertical view",
    FOVEA: "the oracle (no robot has it): at the front camera's place, turned to the approached object's foot each "
           "frame, its view spanning the object's true footprint",
}
STATE = "observation.state"
ACTION = "action"
AFFORDANCE = "affordance"
AFFORDANCE_MASK = "affordance_mask"
CATEGORY = "category"
GT_AFFORDANCE = "gt.affordance"
GT_CATEGORY = "gt.category"
GT_OBJECT_ID = "gt.object_id"

#: Continuous affordances (section 8.2.2) the probes measure, in index order of the
#: ``continuous*`` features, with their units: the horizontal force the drive's push needed and
#: the height at which the arm's cup came to rest (its bottom). Optional features: recordings
#: made before them load without.
CONTINUOUS: tuple[str, ...] = ("push_force", "rest_height")
CONTINUOUS_UNITS: tuple[str, ...] = ("N", "m")
CONTINUOUS_VALUE = "continuous"  # (C,) float32, 0 where not measured
CONTINUOUS_MASK = "continuous_mask"  # (C,) bool, measured on this frame
#: (C,) bool: the value is a lower bound (right-censored): the true value lies above it
CONTINUOUS_CENSORED = "continuous_censored"
CONTINUOUS_FEATURES: tuple[str, ...] = (CONTINUOUS_VALUE, CONTINUOUS_MASK, CONTINUOUS_CENSORED)

#: Features every cap_torch dataset has; readers check for all of them.
REQUIRED_FEATURES: tuple[str, ...] = (
    IMAGE,
    STATE,
    ACTION,
    AFFORDANCE,
    AFFORDANCE_MASK,
    CATEGORY,
    GT_AFFORDANCE,
    GT_CATEGORY,
    GT_OBJECT_ID,
)
