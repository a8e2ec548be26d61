# Default config of the dsmc pipeline: one section per stage (later stages add theirs).
# Override with --config FILE (merged over the built-in defaults) and --set section.key=value.
# `dsmc config --doc` prints every key with its meaning; an unknown key or a wrong type is an error.

ingest:
  units: auto            # auto | m | cm | mm | inch | cmu (CMU ASF: inch/0.45); auto = as stated, else inferred from body size
  up_axis: auto          # auto | x | y | z; auto = the format's convention or what the file states
  rate_hz: null          # override the file's frame rate (for files whose header lies)
  drop_tpose: auto       # auto | always | never: the leading T-pose frame of CMU BVH conversions
  c3d_timeout_s: 120.0   # one C3D parse, in an isolated worker process
  c3d_fallback: true     # retry with the pure-Python c3d package where ezc3d rejects a file
  max_memory_mb: 4096    # address-space limit of an isolated parser process
  require_landmarks: true  # a capture without shoulder/elbow/wrist for at least one arm fails
  mcap_topics: []        # MCAP topics or TF child frames to read; empty = all supported

landmarks:
  preset: auto           # see `dsmc landmarks`
  mapping: {}            # e.g. {right_wrist: "RWRA+RWRB", right_shoulder: RSHO}

character:
  name: default          # configs/characters/<name>.yaml (default: 7-DoF arms; paper6dof) or a path
  height_m: null         # body height that scales the anthropometric segments; null keeps the YAML's

track:                   # the control loop shared by the DSMC and the analytic baseline (dsmc.md section 2)
  controller: dsmc       # outer-loop direction: dsmc (the learned map) or jacobian (analytic baseline: DLS + null space)
  dt: 0.001              # physics and PID step, s (1 kHz)
  kin_every: 10          # physics steps per kinematic tick (100 Hz)
  bandwidth_hz: 4.0      # PID triple pole at -2*pi*bandwidth
  inertia_floor: 0.002   # kg m^2, floor of the effective inertia used for gains
  gain_schedule_every: 10  # re-derive the PID gains from the current inertia every this many ticks (0: once per reach, at its start posture)
  reference_weight: 0.5  # PID proportional setpoint weight (as a prefilter): 1 = plain PID, about 20% step overshoot
  gravity_compensation: true  # false: the paper-faithful PID-only run
  v_max: 1.0             # m/s, task-space speed cap
  k_e: 6.0               # 1/s, task-space P gain
  eta_max: 0.05          # rad per tick
  leash: 0.15            # rad, reference-to-posture distance cap
  gain_floor: 0.05       # x arm length per rad, floor of the task-space gain of a unit joint step
  dls_lambda: 0.03       # m, damped-least-squares damping
  nullspace_k: 0.5       # null-space joint-limit avoidance weight
  success_tol: 0.01      # x arm length
  time_limit_s: 4.0
  stagnation_s: 0.5
  stagnation_frac: 0.001
  dsmc_gain: online      # online: measured task-space gain of the last tick's motion | map: the map's stored gains
  dsmc_search_eps: 0.5   # DSMC map queries: approximate kd-tree search within (1 + eps) of the true K-th neighbour; 0 exact
  tracking_bandwidth_hz: 12.0  # tracking a capture: PID bandwidth (captured gestures are faster than the reaches)
  tracking_v_max: 6.0    # tracking: task-space speed cap, m/s (a waving hand reaches 4-5 m/s)
  tracking_eta_max: 0.3  # tracking: largest joint step per tick, rad
  tracking_leash: 0.6    # tracking: largest reference-to-posture distance, rad
  tracking_lead_s: 0.1   # tracking: aim at each target this much before its captured time (cancels the loop's delay)
  via_radius_rel: 0.02   # tracking: next target when within this fraction of the arm length of the current one
  late_s: 0.1            # tracking: ...or when the current target's time is this many seconds past
  min_time_to_go_s: 0.05 # tracking: speed = distance / max(time left, this), capped at v_max
  max_joint_velocity: 100.0  # rad/s: faster counts as diverged
  loop: planned          # tracking: planned (outer loop ahead on the kinematics, body follows by computed torque) | sensory (the paper's loop through the dynamics)
  plan_iters: 10         # planned: most outer-loop steps per sample of the target path
  plan_tol_rel: 0.001    # planned: a sample is reached within this fraction of the arm length
  plan_posture_k: 0.1    # planned: pull towards mid-range before each sample, rad (0 disables)
  plan_cutoff_hz: 12.0   # planned: zero-phase low-pass of the joint path, Hz (0 disables)

learn:                   # the sensory-motor map, learned by exploring the arm (dsmc.md section 4); cached under data/models
  learner: active        # active (sensory-space novelty test, section 4.2 A) | naive (the paper: joint-space novelty test)
  samples: 20000         # samples p stored in the map (the naive learner needs about 60000)
  seed: 0                # exploration seed: one seed, one map
  side: right            # arm the map is learned on; the other arm mirrors the query direction (y -> -y)
  step_rad: 0.01         # rad, exploratory joint step (and the active learner's probe)
  eps_start: 1.0         # naive: novelty chord at the first sample ...
  eps_min: 0.3           # ... falling as sqrt(1 - i/p) to this floor
  eps_sensory_deg: 20.0  # active: store where the map's own step misses the hand direction by more than this
  limit_aware: true      # active: joint j's step scaled by distance to its nearest limit / half-range + 0.05
  n_neighbors: 40        # K neighbours per query (>= 40 in the paper); the first K samples are always stored
  taper: 2.0             # kernel taper c: the K-th neighbour weighs exp(-c)
  state_scale: 1.0       # 1/rad, weight of the joint angles in the neighbour metric
  sensory_scale: 1.0     # weight of the unit direction in the neighbour metric
  min_acceptance: 0.01   # active: below this share of 1000 candidates stored, the threshold shrinks by 0.85 (to 2 deg)
  max_candidates_factor: 40  # active: stop, with a warning, after samples x this many candidates
  batch: 2048            # candidates per forward-kinematics batch (speed only; the map does not depend on it)

retarget:                # stage 2: hand paths in the character's shoulder frame, scaled to its arm
  end: auto              # auto (hand where the capture has one, else wrist) | hand | wrist
  torso_frame: true      # remove whole-body motion (walking, turning) with a torso frame from both shoulders
  reach_fraction: 0.97   # targets beyond this fraction of the arm length from the shoulder are pulled back (counted)
  max_gap_s: 0.1         # gaps up to this long are interpolated; longer ones split the path into segments
  min_segment_s: 0.25    # shorter segments are dropped (with a warning)
  spike_speed_mps: 10.0  # a one-frame spike leaving both neighbours faster than this (m/s) becomes a gap (counted, warned)
  freeze_s: 1.0          # a landmark point exactly still for longer than this while the others move is reported (warning)

subsample:               # stage 3: adaptive sub-sampling into via-point targets (DPPLA-style)
  tolerance_rel: 0.01    # max synchronous error of the piecewise-linear reconstruction, fraction of arm length
  lowpass_hz: 8.0        # zero-phase Butterworth low-pass before sub-sampling (0 disables)
  lowpass_order: 4       # order of that filter (run forwards and backwards)
  max_segment_s: 1.0     # longest time between two targets; bounds the search (cost linear in length)

run:                     # dsmc run: the whole pipeline per capture
  methods: [dsmc, jacobian]  # controllers tracked on the same targets
  record_hz: 200.0       # joint states, torques and end points recorded at this rate
  body_hz: 30.0          # body transforms recorded at this rate (Foxglove, videos)
  max_duration_s: null   # track at most this much of each capture (null: all of it)
  time_limit_factor: 10.0  # a capture running longer than factor x its duration + base is stopped, failed
  time_limit_base_s: 60.0

video:                   # stage 6: a video per capture, drawn from the recorded body transforms
  enabled: true          # false: plots and report pages only
  fps: 30.0              # the capture's own timing at this frame rate
  width: 1280
  height: 720
  azimuth_deg: 35.0      # camera yaw about Z; 0 looks at the character's front (it faces +X)
  elevation_deg: 12.0    # camera elevation, degrees
  fov_deg: 35.0          # vertical field of view, degrees
  method: dsmc           # the simulated character drawn: dsmc | jacobian
  formats: [webm, mp4]   # webm (VP9, plays in browsers) and mp4 (mp4v)
