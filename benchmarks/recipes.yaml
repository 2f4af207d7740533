# Training recipes compared by benchmarks/learning_curve.py (docs/training.md says what each bought).
# demos: expert episodes (collection seeds 0..); env: task options of the dataset and evaluation;
# steps: the training budget; train: TrainConfig overrides (the policy section included).

# The old demo's network and lr, as in the issue's check (two [32, 64] U-Nets, horizon 8).
unet_h8:
  demos: 120
  steps: 6000
  train: {batch_size: 32, lr: 1.0e-3, warmup_steps: 50,
          policy: {horizon: 8, n_action_steps: 4, down_dims: [32, 64]}}

# The residual-MLP head (matmuls only), Diffusion Policy's Push-T window, more demonstrations.
mlp_h16:
  demos: 300
  steps: 8000
  train: {batch_size: 64, lr: 1.0e-3, warmup_steps: 200,
          policy: {head: mlp, horizon: 16, n_action_steps: 8, mlp_width: 256, mlp_blocks: 3}}

# The same with absolute actions (commanded positions) instead of displacements.
mlp_h16_abs:
  demos: 300
  env: {action_mode: absolute}
  steps: 8000
  train: {batch_size: 64, lr: 1.0e-3, warmup_steps: 200,
          policy: {head: mlp, horizon: 16, n_action_steps: 8, mlp_width: 256, mlp_blocks: 3}}
