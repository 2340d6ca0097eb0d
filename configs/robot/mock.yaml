# Mock robot: a kinematic end-effector over a rendered tabletop (no hardware). Base frame: table top at z = 0,
# x forward, y to the robot's left. Load with RobotConfig.from_yaml; the adapter block is MockSettings.
robot: mock
# 10 Hz: the scripted expert moves 3 cm a tick, so the policy's 8-step chunk spans most of a reach, and the
# chunks of "push left", "push right" and "put" from one start differ by 5-9 cm instead of 2.5-5 cm at 20 Hz:
# enough for a tiny model trained from scratch to learn to read the instruction (see docs/training-log.md).
control_hz: 10.0
cameras:
  # Third-person, over the robot's shoulder: 15 cm behind the base, 0.7 m up, looking at (0.5, 0, 0.02).
  # 112 px: twice the tiny model's input, and what its demonstrations are recorded at (a policy sees at run time
  # exactly the pixels it was trained on, after the same resize).
  - name: cam_high
    width: 112
    height: 112
    intrinsics: [[120.0, 0.0, 55.75], [0.0, 120.0, 55.75], [0.0, 0.0, 1.0]]
    extrinsic:  # base_from_camera, OpenCV camera axes (x right, y down, z forward)
      - [0.0, -0.722873, 0.690981, -0.15]
      - [-1.0, 0.0, 0.0, 0.0]
      - [0.0, -0.690981, -0.722873, 0.7]
      - [0.0, 0.0, 0.0, 1.0]
  # On the hand: pose follows the end-effector (adapter.ee_from_wrist_camera), so no fixed extrinsic here.
  - name: cam_wrist
    width: 112
    height: 112
    intrinsics: [[80.0, 0.0, 55.75], [0.0, 80.0, 55.75], [0.0, 0.0, 1.0]]
safety:
  max_step_translation_m: 0.04  # 0.4 m/s at 10 Hz
  max_step_rotation_rad: 0.3  # 3 rad/s
  workspace_min: [0.15, -0.45, 0.0]
  workspace_max: [0.85, 0.45, 0.5]
  gripper_debounce_ticks: 2
  watchdog_s: 0.5
  # Rendered frames are of the tick's own instant; a camera source given to MockRobot is held to this age.
  max_frame_age_s: 0.1
# Where the operator's `h` (go home) moves the arm, slowly and through the safety clamp: [x, y, z, rx, ry, rz], base
# frame. The mock's episodes start near its adapter.home; this is the same pose.
home: [0.45, 0.0, 0.30, 3.141593, 0.0, 0.0]
# The consistency monitor (docs/robot-client.md, "Consistency monitor"): when the policy's trajectory and action heads
# disagree (the mean of the chunks' position_mean_m over the last `window` chunks), commands take slow_factor of
# the clamp's step past slow_above and the arm holds past hold_above, or while a chunk jumps from the previous one by
# more than jump_above. `calibrated`: the checkpoint's thresholds, from the server's hello; a checkpoint without them
# leaves the monitor off (without jump_above, the jump check), with a warning. Delete the block to turn it off.
monitor:
  slow_above: calibrated  # metres, or calibrated
  hold_above: calibrated
  window: 5  # chunks
  slow_factor: 0.5
  jump_above: calibrated  # a chunk this far (metres) from the previous one holds the arm; delete: no jump check
adapter:
  episode_steps: 150  # 15 s at 10 Hz
  max_speed_m_s: 0.5
  max_rotation_speed_rad_s: 3.0
  tracking_time_constant_s: 0.03
  gripper_close_time_s: 0.2
  expert_speed_m_s: 0.3  # the scripted expert: 3 cm a tick at 10 Hz
  expert_turn_rad_s: 1.6
  home: [0.45, 0.0, 0.30, 3.141593, 0.0, 0.0]  # pose6: tool point 30 cm above the table, pointing down
  start_jitter_m: [0.08, 0.15, 0.05]  # each episode starts up to this far from home (per axis, from its seed)
  advance_on_command: true  # each send_target / hold advances the simulation by 1 / control_hz
  blocks_per_scene: [3, 4]  # differently coloured blocks in a scene, [min, max]: the colour picks one
  families: [put_in_bowl, push, stack]  # posed, recorded and run in turn; stack needs blocks_per_scene min >= 2
  wrist_camera: cam_wrist
  ee_from_wrist_camera:  # 4 cm ahead of the fingers, 6 cm up, tilted 25 deg back towards them
    - [0.906308, 0.0, -0.422618, 0.04]
    - [0.0, 1.0, 0.0, 0.0]
    - [0.422618, 0.0, 0.906308, -0.06]
    - [0.0, 0.0, 0.0, 1.0]
