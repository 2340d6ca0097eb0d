# OASIS tiny for the mock robot: oasis-tiny's sizes (same classes, so the same key names) with the mock's camera
# names, so a checkpoint trained on mock demonstrations serves `oasis-robot run --robot mock` directly. The bundled
# checkpoint oasis_server/assets/oasis-tiny-mock.safetensors is this model (configs/train/oasis-tiny-mock.yaml).
# Unlike oasis-tiny its depth model trains: trained from scratch, there are no DA3 weights worth freezing, and the
# predictor reads the depth tokens most (a frozen random network only carries what chance put in it).
# 7 px patches (an 8x8 grid on the 56 px input) instead of oasis-tiny's 14: a 4 cm block is ~3 px here, and on a
# 4x4 grid a from-scratch model did not learn where it is (see docs/training-log.md); depth on the
# third-person view only and 2 predictor layers pay for part of the longer sequences.
# The instruction needs three things a pretrained VLM would not (each off in the paper's config): the bare
# instruction as the prompt, unit-scale word embeddings, and the predictor's queries started from the mean
# language state. Without them the model ignored the words entirely (see docs/training-log.md).
# The words also scale and shift the towers' patch embeddings (instruction_film, off in the paper's config): without
# it a from-scratch model never learned which block a colour names (benchmarks/grounding.py). And the predictor's
# queries start from the state too (heads.state_queries, off in the paper's config): without it the trajectory is as
# coarse as the third-person view, and grasps landed centimetres off (2 of 24 against 11 of 24 in closed loop).
name: oasis-tiny-mock
image_size: 56
cameras: [cam_high, cam_wrist]
trajectory_frame: cam_high
prompt: instruction
instruction_film: true

featurizer:                      # DINO-like: cls + 4 registers, LayerScale
  embed_dim: 32
  depth: 3
  num_heads: 2
  mlp_ratio: 4.0
  patch_size: 7
  class_token: true
  reg_tokens: 4
  no_embed_class: true
  init_values: 1.0e-5
  global_pool: token
  tap: 1                         # second-to-last
  mean: [0.484375, 0.455078125, 0.40625]
  std: [0.228515625, 0.2236328125, 0.224609375]
  timm_id: ""

fused_featurizer:                # SigLIP-like: no cls, attention-pool head (unused)
  embed_dim: 48
  depth: 3
  num_heads: 2
  mlp_ratio: 3.7362
  patch_size: 7
  class_token: false
  reg_tokens: 0
  no_embed_class: false
  init_values: null
  global_pool: map
  tap: 1
  mean: [0.5, 0.5, 0.5]
  std: [0.5, 0.5, 0.5]
  timm_id: ""

projector:
  hidden_dim: 320                # 80 -> 320 -> 64 -> 64

llm:
  vocab_size: 320                # room for the word tokenizer of the mock's tasks (~50 tokens) or the byte one (259)
  hidden_size: 64
  intermediate_size: 128
  num_hidden_layers: 2
  num_attention_heads: 4
  num_key_value_heads: 2
  rope_theta: 1000000.0
  rms_norm_eps: 1.0e-6
  max_position_embeddings: 32768
  tie_word_embeddings: true
  feature_layer: -1
  embedding_init_std: 1.0

depth:
  embed_dim: 32
  depth: 4
  num_heads: 2
  mlp_ratio: 4.0
  patch_size: 7
  pos_grid: 8                    # the 56 px input's grid at 7 px patches
  init_values: 1.0
  out_layers: [0, 1, 2, 3]
  features: 16
  out_channels: [8, 16, 32, 32]
  taps: T1
  views: [cam_high]
  proj_hidden: null
  frozen: false
  mean: [0.485, 0.456, 0.406]
  std: [0.229, 0.224, 0.225]

heads:
  hidden_dim: 64
  num_heads: 2
  predictor_layers: 2
  decoder_layers: 2
  mlp_ratio: 3.0
  chunk_size: 8
  state_dim: 7
  action_dim: 7
  rope_theta: 10000.0
  instruction_queries: true
  state_queries: true
