# The mock recipe of the bundled checkpoint (oasis_server/assets/oasis-tiny-mock.safetensors): a tiny OASIS trained
# from scratch on scripted-expert demonstrations of the mock suite (at 10 Hz). From the repository root, one command
# records the demonstrations (into out/mock-demos, unless they are already there), runs the pointing stage and trains:
#
#   oasis-train --recipe configs/train/oasis-tiny-mock.yaml          # 30 minutes on 2 cores: the bundled checkpoint
#
# That one command wrote the bundled checkpoint's weights (2026-12-25; 46 of 50 in closed loop, stack 13 of 16), which
# then got its monitor calibration (oasis-ckpt calibrate-monitor, docs/training.md). Another draw lands elsewhere: the
# recipe before camera jitter did 44 of 50 at seed 0, 24 at --seed 1, 41 at --seed 2; see docs/training-log.md.
#
# Demonstration scenes use seeds 1,000,000 .. 1,000,999 and the pointing stage's 5,000,000 on (held out: 6,000,000 on):
# any evaluation seed range below 1,000,000 is unseen.
record:
  robot: configs/robot/mock.yaml
  episodes: 1000      # scene variety is what makes the policy generalise to new layouts
  seed: 1000000
  family_weights: {stack: 2}  # 500 stack scenes, 250 each of put and push: stack needs both blocks found to 2-3 cm
                              # (at 267 each, 41 of 50 and stack 8 of 16; docs/training-log.md)
  hover_noise_m: 0.04 # the arm sent beside the points the expert descends onto, kept there to the bottom, then
                      # eased back: the final alignment a perfect expert never shows (docs/training-log.md)
  camera_jitter_m: 0.02   # each scene seen from cam_high moved up to 2 cm and turned up to 3 degrees off its
  camera_jitter_deg: 3.0  # calibration, its trajectory labelled in the frame it was in: the trajectory head reads the
                          # camera's pose off the image, so a camera knocked after calibration shows in the
                          # consistency monitor (4 cm / 6 degrees: 31 of 50; docs/training-log.md)
dataset: out/mock-demos
model_config: configs/model/oasis-tiny-mock.yaml
out: oasis_server/assets/oasis-tiny-mock.safetensors
pointing:             # first, what a pretrained VLM would bring: which block a colour names
                      # (oasis_server/train/mock_recipe/pointing.py).
  robot: configs/robot/mock.yaml  # on the first frames of 1500 scenes and a carry frame each, until 0.9 of 200 held-out
  steps: 2000                     # ones are pointed at (1500 steps), at most 2000; without it the policy never read the
  until: 0.9                      # colour (docs/training-log.md)
  scenes: 1500
steps: 4000           # closed loop 44 of 50 (the bundled checkpoint; docs/training-log.md)
batch_size: 32        # samples a step, split across torchrun's processes
lr: 2.0e-3            # the paper's 2e-4 suits a pretrained 1.7B model; this tiny one learns from scratch
warmup_steps: 200
traj_weight: 1.0      # lambda; the paper's 0.1 is for a pretrained VLM. From scratch, the camera-frame trajectory
                      # is what teaches the tiny model to find the named block: at 0.1 it learned to read either the
                      # instruction or the image in the approach, not both (see docs/training-log.md)
loss: mse             # squared errors: under the paper's L1 a from-scratch model sits at the median motion for
                      # thousands of steps (see oasis_server/model/losses.py and docs/training-log.md)
seed: 0
save_every: 1000
action_frame: base    # motion in the base frame: the same for every gripper yaw, so far easier for a tiny model
pose_source: action  # the commanded poses: with hover offsets the measured ones are not where the expert aimed
threads: 1            # a second thread is ~15% faster a step but rounds differently: another model
