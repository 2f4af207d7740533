# the demo's network and budget (sheafpolicy/evaluate/demo.py), shared by every method in the reduced-budget protocol runs
batch_size: 32
lr: 0.001
warmup_steps: 50
policy:
  horizon: 8
  n_action_steps: 4
  down_dims: [32, 64]
