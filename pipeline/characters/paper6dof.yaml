# The paper's arm (Marteau & Gibet, ISDA 2007): per arm shoulder 3, elbow 1, wrist 2 = 6 DoF, and
# fingers of 4 DoF. Everything not set here is as in default.yaml (the built-in tables).
description: two 6-DoF arms (shoulder 3, elbow 1, wrist 2) and 4-DoF fingers, as in the paper
height_m: 1.75
mass_kg: 73.0
sex: male
root: fixed

arm:
  layout: 6dof
  end_point: met3
  limits_deg:
    shoulder_elevation: [-40, 170]
    shoulder_plane: [-70, 80]
    shoulder_rotation: [-90, 80]
    elbow_flexion: [0, 145]
    wrist_flexion: [-70, 80]
    wrist_deviation: [-30, 20]
  neutral_deg:
    shoulder_elevation: 10
    shoulder_plane: 0
    shoulder_rotation: 0
    elbow_flexion: 20
    wrist_flexion: 0
    wrist_deviation: 0
  torque_limits:
    shoulder: 80
    elbow: 50
    wrist: 10
