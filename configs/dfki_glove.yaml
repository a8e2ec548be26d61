# The DFKI marker glove (dfki-ric/hand_embodiment's Qualisys recordings, a right hand): its landmark names.
# dsmc run <file> --config configs/dfki_glove.yaml
# hand_left and hand_right sit either side of the wrist on the back of the hand (hand_left on the thumb's
# side), hand_top further along it; the fingers' <finger>_middle and <finger>_tip markers are found by
# their names (README, "Fingers from a marker glove").
ingest:
  up_axis: z      # Qualisys' axes, kept by the recording's TRC copy (a TRC is otherwise read as OpenSim's, Y up)
landmarks:
  mapping:
    right_shoulder: right_shoulder
    right_elbow: right_elbow
    right_wrist: hand_left+hand_right
    right_hand: hand_top
    right_radial: hand_left
    right_ulnar: hand_right
