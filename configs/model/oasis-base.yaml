# OASIS at the paper's sizes (arXiv 2605.25829, appendix tables): Prismatic dinosiglip-224px + Qwen2.5-0.5B,
# DA3METRIC-LARGE, predictor 4 blocks + decoder 2 blocks at D = 896 with 8 heads, H = 8, two 224 px views.
# Every field is listed; choices the paper leaves open are marked "open" and keep their documented default.
name: oasis-base
image_size: 224
cameras: [third_person, wrist]   # VLM order: third-person view first, then wrist (Prismatic / LIBERO order)
trajectory_frame: third_person   # the trajectory is predicted in the third-person camera's frame

featurizer:                      # DINOv2 ViT-L/14 + 4 registers (timm vit_large_patch14_reg4_dinov2.lvd142m)
  embed_dim: 1024
  depth: 24
  num_heads: 16
  mlp_ratio: 4.0
  patch_size: 14
  class_token: true
  reg_tokens: 4
  no_embed_class: true
  init_values: 1.0e-5
  global_pool: token
  tap: 22                        # second-to-last block, no final norm (Prismatic)
  mean: [0.484375, 0.455078125, 0.40625]         # ImageNet rounded to bf16, as Prismatic's processor uses
  std: [0.228515625, 0.2236328125, 0.224609375]
  timm_id: vit_large_patch14_reg4_dinov2.lvd142m

fused_featurizer:                # SigLIP (v1) SO400M/14 (timm vit_so400m_patch14_siglip_224.webli)
  embed_dim: 1152
  depth: 27
  num_heads: 16
  mlp_ratio: 3.7362
  patch_size: 14
  class_token: false
  reg_tokens: 0
  no_embed_class: false
  init_values: null
  global_pool: map
  tap: 25
  mean: [0.5, 0.5, 0.5]
  std: [0.5, 0.5, 0.5]
  timm_id: vit_so400m_patch14_siglip_224.webli

projector:
  hidden_dim: 8704               # 4 x (1024 + 1152): fc1 2176->8704, fc2 8704->896, fc3 896->896

llm:                             # Qwen2.5-0.5B body (transformers.Qwen2Model), Prismatic's padded vocab
  vocab_size: 151936
  hidden_size: 896
  intermediate_size: 4864
  num_hidden_layers: 24
  num_attention_heads: 14
  num_key_value_heads: 2
  rope_theta: 1000000.0
  rms_norm_eps: 1.0e-6
  max_position_embeddings: 32768
  tie_word_embeddings: true
  feature_layer: -1              # open: which hidden state feeds h_l / h_v; -1 = last (post final norm)

depth:                           # DA3METRIC-LARGE: plain DINOv2 ViT-L/14 backbone + DPT head (frozen)
  embed_dim: 1024
  depth: 24
  num_heads: 16
  mlp_ratio: 4.0
  patch_size: 14
  pos_grid: 37                   # pos_embed stored at 518 px (1 + 37^2 entries), resampled to 16x16
  init_values: 1.0
  out_layers: [4, 11, 17, 23]
  features: 256
  out_channels: [256, 512, 1024, 1024]
  taps: T1                       # open: T1 = 4 normed backbone taps (DPT head unused), T2 = DPT maps, T3 = fused map
  views: null                    # open: which cameras go through DA3; null = both
  proj_hidden: null              # each tap: fc1 1024->1024 GELU fc2 1024->896 (7.9M for 4 taps)
  frozen: true
  mean: [0.485, 0.456, 0.406]    # exact ImageNet statistics (DA3's own preprocessing)
  std: [0.229, 0.224, 0.225]

# Linear projections + state embedding (paper: 0.01B) = the 4 depth-tap MLPs (7.87M) + lang_proj and
# vis_proj (896->896 each, 1.61M) + the state embedding (7->896) = 9.5M.
heads:
  hidden_dim: 896
  num_heads: 8
  predictor_layers: 4
  decoder_layers: 2
  # open: MLP width. Block = RoPE self-attn + cross-attn + MLP. A 4x MLP gives 12.8M/block -> 77M for the
  # 6 blocks, 10% over the paper's 0.07B; 3x gives 11.3M/block -> 67.6M.
  mlp_ratio: 3.0
  chunk_size: 8
  state_dim: 7
  action_dim: 7
  rope_theta: 10000.0            # open: RoPE base over the 8 query positions
