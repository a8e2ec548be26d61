"""Anthropometric tables of the built-in character: de Leva's segments, the fingers, joint ranges and postures.

De Leva's lengths are in metres at the table's reference stature (the builder scales them by height),
the hand's in fractions of hand length; angles in degrees, with the signs of the builder's axis
conventions (pipeline/sim/builder.py, ``Builder.arm``); torques in N·m.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Segment:
    """One row of de Leva's Table 4, at that table's reference stature.

    Attributes:
        length: metres between the two endpoints at the reference stature.
        mass: fraction of body mass.
        com: centre of mass from the first endpoint, fraction of ``length``.
        r_sag, r_trans, r_long: radii of gyration about the sagittal (antero-posterior), transverse
            (medio-lateral) and longitudinal axes through the CM, fractions of ``length``.
    """

    length: float
    mass: float
    com: float
    r_sag: float
    r_trans: float
    r_long: float


# de Leva P. (1996) Adjustments to Zatsiorsky-Seluyanov's segment inertia parameters.
# J. Biomech. 29(9):1223-1230, Table 4 (segment lengths in mm there; metres here). Endpoints:
#   head      VERT-CERV (vertex to 7th cervical vertebra), CM from VERT   (table 4, lower half)
#   trunk     MIDS-MIDH (mid shoulder joint centres to mid hip joint centres), CM from MIDS
#   upper_arm SJC-EJC, forearm EJC-WJC, hand WJC-MET3 (3rd metacarpal head), CM from the first
#   hand_length: WJC-DA3 (tip of the middle finger), used only to size the fingers
#   trunk_cerv:  CERV-MIDH length, used only to place MIDH below CERV (the vertical layout)
#   trunk split (a character with a waist): upper_trunk CERV-XYPH and mid_trunk XYPH-OMPH (CM from the
#   first endpoint) make the torso; lower_trunk OMPH-MIDH (CM from OMPH) is the pelvis. Their lengths
#   sum to trunk_cerv and their masses to the trunk's.
DE_LEVA: dict[str, dict[str, Any]] = {
    "male": {
        "stature": 1.741,
        "mass": 73.0,
        "head": Segment(0.2429, 0.0694, 0.5002, 0.303, 0.315, 0.261),
        "trunk": Segment(0.5155, 0.4346, 0.4310, 0.384, 0.358, 0.197),
        "upper_arm": Segment(0.2817, 0.0271, 0.5772, 0.285, 0.269, 0.158),
        "forearm": Segment(0.2689, 0.0162, 0.4574, 0.276, 0.265, 0.121),
        "hand": Segment(0.0862, 0.0061, 0.7900, 0.628, 0.513, 0.401),
        "hand_length": 0.1879,
        "trunk_cerv": 0.6033,
        "upper_trunk": Segment(0.2421, 0.1596, 0.5066, 0.505, 0.320, 0.465),
        "mid_trunk": Segment(0.2155, 0.1633, 0.4502, 0.482, 0.383, 0.468),
        "lower_trunk": Segment(0.1457, 0.1117, 0.6115, 0.615, 0.551, 0.587),
    },
    "female": {
        "stature": 1.735,
        "mass": 61.9,
        "head": Segment(0.2437, 0.0668, 0.4841, 0.271, 0.295, 0.261),
        "trunk": Segment(0.4979, 0.4257, 0.3782, 0.379, 0.361, 0.182),
        "upper_arm": Segment(0.2751, 0.0255, 0.5754, 0.278, 0.260, 0.148),
        "forearm": Segment(0.2643, 0.0138, 0.4559, 0.261, 0.257, 0.094),
        "hand": Segment(0.0780, 0.0056, 0.7474, 0.531, 0.454, 0.335),
        "hand_length": 0.1701,
        "trunk_cerv": 0.6148,
        "upper_trunk": Segment(0.2280, 0.1545, 0.5050, 0.466, 0.314, 0.449),
        "mid_trunk": Segment(0.2053, 0.1465, 0.4512, 0.433, 0.354, 0.415),
        "lower_trunk": Segment(0.1815, 0.1247, 0.4920, 0.433, 0.402, 0.444),
    },
}

# Fingers: Buchholz B, Armstrong TJ, Goldstein SA (1992) Anthropometric data for describing the
# kinematics of the human hand. Ergonomics 35(3):261-273: kinematic segment lengths as fractions
# of hand length (wrist crease to the tip of the middle finger; we use de Leva's WJC-DA3).
# Thumb: metacarpal, proximal, distal; fingers: proximal, middle, distal phalanx.
FINGER_LENGTHS: dict[str, tuple[float, float, float]] = {
    "thumb": (0.251, 0.196, 0.158),
    "index": (0.265, 0.143, 0.097),
    "middle": (0.277, 0.170, 0.108),
    "ring": (0.259, 0.165, 0.107),
    "little": (0.206, 0.117, 0.093),
}
#: Metacarpal lengths of the four fingers (Buchholz et al. 1992), fractions of hand length: the
#: MCP joints sit this much proximal of the 3rd MCP (de Leva's MET3) relative to the middle finger.
METACARPAL_LENGTHS = {"index": 0.374, "middle": 0.373, "ring": 0.336, "little": 0.295}
#: MCP joint positions across the palm (radial +), fractions of hand breadth, from the 3rd metacarpal axis.
MCP_ACROSS = {"index": 0.26, "middle": 0.0, "ring": -0.22, "little": -0.42}
#: Hand (metacarpal) breadth as a fraction of hand length (adult mean ratio, ANSUR II: ~90/194 mm).
HAND_BREADTH = 0.46
#: Phalanx radius = this x hand length x finger factor x segment factor (a 19 mm proximal index phalanx).
FINGER_RADIUS = 0.047
FINGER_FACTOR = {"thumb": 1.15, "index": 1.0, "middle": 1.0, "ring": 0.95, "little": 0.85}
SEGMENT_FACTOR = (1.0, 0.9, 0.8)
#: Soft-tissue density, kg/m^3 (Dempster 1955 gives 1.05-1.16 for limb segments): finger masses are
#: solid cylinders of this density; the palm takes the rest of de Leva's hand mass.
TISSUE_DENSITY = 1100.0

# Arm DoFs (the built-in layouts): joint name, DART joint type, DoF names (without the side prefix).
ARM_LAYOUTS: dict[str, tuple[tuple[str, str, tuple[str, ...]], ...]] = {
    "7dof": (
        ("shoulder", "EulerJoint", ("shoulder_elevation", "shoulder_plane", "shoulder_rotation")),
        ("elbow", "RevoluteJoint", ("elbow_flexion",)),
        ("forearm", "RevoluteJoint", ("forearm_pronation",)),
        ("wrist", "UniversalJoint", ("wrist_flexion", "wrist_deviation")),
    ),
    "6dof": (
        ("shoulder", "EulerJoint", ("shoulder_elevation", "shoulder_plane", "shoulder_rotation")),
        ("elbow", "RevoluteJoint", ("elbow_flexion",)),
        ("wrist", "UniversalJoint", ("wrist_flexion", "wrist_deviation")),
    ),
}

# Human ranges of motion (degrees; signs as in the builder's axis conventions, see Builder.arm):
# shoulder_elevation: in the scapular plane (45 deg anterior of the frontal plane), + raises the arm;
# shoulder_plane: out of that plane, + towards anterior-medial (horizontal flexion); the Euler
#   sequence locks at +-90 here, i.e. with the humerus horizontal at 45 deg medial of forward or
#   45 deg behind lateral: the two ends of the human horizontal range, kept outside the limits;
# shoulder_rotation: about the humerus, + internal; elbow_flexion: 0 = straight;
# forearm_pronation: 0 = thumb forward (palm medial), + pronation; wrist_flexion: + towards the
# palm; wrist_deviation: + radial. Sources: AAOS/Kapandji-style norms (flexion 180, extension 60,
# rotation 70-90, elbow 145, pronation/supination 80-85, wrist 80/70, deviation 20/30).
ARM_LIMITS_DEG: dict[str, tuple[float, float]] = {
    "shoulder_elevation": (-40.0, 170.0),
    "shoulder_plane": (-70.0, 80.0),
    "shoulder_rotation": (-90.0, 80.0),
    "elbow_flexion": (0.0, 145.0),
    "forearm_pronation": (-85.0, 80.0),
    "wrist_flexion": (-70.0, 80.0),
    "wrist_deviation": (-30.0, 20.0),
}
ARM_NEUTRAL_DEG: dict[str, float] = {
    "shoulder_elevation": 10.0,
    "shoulder_plane": 0.0,
    "shoulder_rotation": 0.0,
    "elbow_flexion": 20.0,
    "forearm_pronation": 0.0,
    "wrist_flexion": 0.0,
    "wrist_deviation": 0.0,
}
ARM_TORQUE_LIMITS: dict[str, float] = {"shoulder": 80.0, "elbow": 50.0, "forearm": 10.0, "wrist": 10.0}
"""N·m per DoF of each joint (dsmc.md §2.3: human-like limits)."""

# Finger DoFs: the thumb has CMC (2: flexion across the palm, palmar abduction), MCP, IP; the other
# four MCP (2: flexion, abduction away from the middle finger; the middle finger's + is radial),
# PIP, DIP. Keys as in the YAML; full names are <side>_<finger>_<key without "thumb_">.
THUMB_DOFS = ("thumb_cmc_flexion", "thumb_cmc_abduction", "thumb_mcp", "thumb_ip")
FINGER_DOFS = ("mcp_flexion", "mcp_abduction", "pip", "dip")
FINGER_LIMITS_DEG: dict[str, tuple[float, float]] = {
    "thumb_cmc_flexion": (-20.0, 50.0),
    "thumb_cmc_abduction": (0.0, 60.0),
    "thumb_mcp": (-10.0, 60.0),
    "thumb_ip": (-15.0, 80.0),
    "mcp_flexion": (-20.0, 90.0),
    "mcp_abduction": (-20.0, 20.0),
    "pip": (0.0, 110.0),
    "dip": (-10.0, 80.0),
}
FINGER_NEUTRAL_DEG: dict[str, float] = {
    "thumb_cmc_flexion": 10.0,
    "thumb_cmc_abduction": 30.0,
    "thumb_mcp": 10.0,
    "thumb_ip": 10.0,
    "mcp_flexion": 20.0,
    "mcp_abduction": 0.0,
    "pip": 30.0,
    "dip": 15.0,
}

# The trunk's joints (a character with trunk.waist / trunk.neck): each an EulerJoint whose three DoFs
# turn, in this order, about the body's medio-lateral axis (flexion, + forward), its antero-posterior
# axis (lateral bending, + to the left) and its long axis (axial rotation, + to the left, i.e.
# counter-clockwise seen from above), intrinsic: R = Ry(flexion) R(-x)(bending) Rz(rotation).
TRUNK_JOINTS: dict[str, tuple[str, ...]] = {
    "waist": ("waist_flexion", "waist_lateral_bending", "waist_axial_rotation"),
    "neck": ("neck_flexion", "neck_lateral_bending", "neck_axial_rotation"),
}
# Human ranges of motion, degrees. Thoracolumbar spine (AAOS, Greene & Heckman 1994, The Clinical
# Measurement of Joint Motion): flexion 80, extension 25, lateral bending 35, rotation 45. Cervical
# spine (AAOS norms, with Kapandji's larger extension and rotation): flexion 50, extension 60, lateral
# bending 45, rotation 80.
TRUNK_LIMITS_DEG: dict[str, tuple[float, float]] = {
    "waist_flexion": (-25.0, 80.0),
    "waist_lateral_bending": (-35.0, 35.0),
    "waist_axial_rotation": (-45.0, 45.0),
    "neck_flexion": (-60.0, 50.0),
    "neck_lateral_bending": (-45.0, 45.0),
    "neck_axial_rotation": (-80.0, 80.0),
}
TRUNK_NEUTRAL_DEG: dict[str, float] = {k: 0.0 for k in TRUNK_LIMITS_DEG}
TRUNK_TORQUE_LIMITS: dict[str, float] = {"waist": 200.0, "neck": 40.0}
"""N·m per DoF: trunk extensors' isometric peak ~200-300 N·m, neck extensors' ~30-50 N·m (adult male)."""
