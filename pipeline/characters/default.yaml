# The built-in character: a pelvis fixed in the world, a 3-DoF waist, a torso, a 3-DoF neck, a head,
# two 7-DoF arms, two five-fingered hands.
# Segment lengths, masses, centres of mass and inertias: de Leva (1996), scaled by height_m and mass_kg;
# fingers: Buchholz et al. (1992) (pipeline/sim/anthropometry.py states both tables).
# World frame: Z up, metres; the character faces +X, its left is +Y. Angles here in degrees.
# Zero posture: arms hanging straight down, palms facing the thighs, thumbs forward.
description: two 7-DoF arms (shoulder 3, elbow 1, forearm pronation 1, wrist 2) and 4-DoF fingers
height_m: 1.75          # stature; every length scales with it (male table: shoulder joint centres at 0.810 x height)
mass_kg: 73.0           # body mass; null: height at de Leva's reference BMI
sex: male               # male | female: which de Leva table
root: fixed             # fixed: the root (pelvis; torso without a waist) welded to the world; free: FreeJoint held by stiff springs (root_hold)
dt: 0.001               # physics time step, s (Character.load(dt=...) overrides)
enforce_limits: true    # DART enforces joint limits
self_collision: arms    # arms: a hand or forearm collides with the torso, the head and the other arm (DART's
                        # contacts stop it at the surface; the depth is counted); hands: only a hand collides
                        # (a forearm is counted); measure: detected and counted, not stopped; true: every
                        # non-adjacent pair; false: shapes are for drawing only. Fingers never collide.
                        # (README, Self-collision)

trunk:
  waist: true           # pelvis -> torso, 3 DoF at the navel (de Leva's OMPH); trunk split as de Leva's
                        # lower trunk (pelvis) / middle + upper trunk (torso)
  neck: true            # torso -> head, 3 DoF at CERV (the 7th cervical vertebra)
  damping: 0.0          # viscous damping on each trunk DoF, N·m·s/rad
  limits_deg:           # [lower, upper]; sources: AAOS (Greene & Heckman 1994) thoracolumbar and cervical
                        # norms, Kapandji for cervical extension and rotation
    waist_flexion: [-25, 80]          # + forward (extension 25, flexion 80)
    waist_lateral_bending: [-35, 35]  # + to the left
    waist_axial_rotation: [-45, 45]   # + to the left (counter-clockwise seen from above)
    neck_flexion: [-60, 50]
    neck_lateral_bending: [-45, 45]
    neck_axial_rotation: [-80, 80]
  neutral_deg:          # upright: the torso-fixed frame (the arms' frame) is the torso at this posture
    waist_flexion: 0
    waist_lateral_bending: 0
    waist_axial_rotation: 0
    neck_flexion: 0
    neck_lateral_bending: 0
    neck_axial_rotation: 0
  torque_limits:        # N·m, each DoF of the joint
    waist: 200
    neck: 40

arm:
  layout: 7dof          # 7dof | 6dof (shoulder 3, elbow 1, wrist 2: the paper's)
  end_point: met3       # met3: head of the 3rd metacarpal (de Leva's hand endpoint) | palm: midway wrist-met3
  shoulder_width: 0.20  # distance between the shoulder joint centres, fraction of height
  damping: 0.0          # viscous damping on each arm DoF, N·m·s/rad
  limits_deg:           # [lower, upper]
    shoulder_elevation: [-40, 170]  # in the scapular plane (45 deg anterior of frontal); + raises the arm
    shoulder_plane: [-70, 80]       # out of that plane, + anterior-medial; the Euler sequence locks at +-90
    shoulder_rotation: [-90, 80]    # about the humerus, + internal
    elbow_flexion: [0, 145]
    forearm_pronation: [-85, 80]    # 0: thumb forward; + pronation
    wrist_flexion: [-70, 80]        # + towards the palm
    wrist_deviation: [-30, 20]      # + radial
  neutral_deg:          # the posture after load: arms hanging, slightly flexed
    shoulder_elevation: 10
    shoulder_plane: 0
    shoulder_rotation: 0
    elbow_flexion: 20
    forearm_pronation: 0
    wrist_flexion: 0
    wrist_deviation: 0
  torque_limits:        # N·m, for each DoF of the joint
    shoulder: 80
    elbow: 50
    forearm: 10
    wrist: 10

hand:
  fingers: true         # five fingers of 4 DoF: MCP (or thumb CMC) 2, PIP 1, DIP 1
  stiffness: 1.0        # joint spring towards neutral on each finger DoF, N·m/rad (implicit in DART)
  damping: 0.05         # joint damping on each finger DoF, N·m·s/rad
  torque_limit: 1.0     # N·m per finger DoF, where a capture's finger angles drive them
  limits_deg:
    thumb_cmc_flexion: [-20, 50]    # across the palm
    thumb_cmc_abduction: [0, 60]    # palmar abduction
    thumb_mcp: [-10, 60]
    thumb_ip: [-15, 80]
    mcp_flexion: [-20, 90]
    mcp_abduction: [-20, 20]        # + away from the middle finger (middle: + radial)
    pip: [0, 110]
    dip: [-10, 80]
  neutral_deg:
    thumb_cmc_flexion: 10
    thumb_cmc_abduction: 30
    thumb_mcp: 10
    thumb_ip: 10
    mcp_flexion: 20
    mcp_abduction: 0
    pip: 30
    dip: 15

root_hold:              # root: free only
  linear_stiffness: 1.0e+6   # N/m
  linear_damping: 1.5e+4     # N·s/m
  angular_stiffness: 1.0e+5  # N·m/rad
  angular_damping: 1.5e+3    # N·m·s/rad
