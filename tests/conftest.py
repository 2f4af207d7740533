import os

import torch
from hypothesis import settings

# Tiny tensors gain nothing from two threads, and thread spinning on a shared 2-core
# machine makes them much slower; one thread also keeps results bit-reproducible.
torch.set_num_threads(1)
os.environ.setdefault("MUJOCO_GL", "egl")

settings.register_profile("sheafpolicy", deadline=None, max_examples=40, derandomize=True, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "sheafpolicy"))
