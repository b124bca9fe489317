"""The learned models of ReQueST and their training jobs.

- :mod:`models.frames` - uint8 (..., 72, 96, 3) on disk <-> float (..., 3, 72, 96) in models
- :mod:`models.dynamics` - ``DynamicsModel`` (encode / next / rollout / decode / imagine),
  ``Latent``, the overshooting loss
- :mod:`models.reward` - ``RewardModel``, ``RewardEnsemble`` (predict -> mean, std)
- :mod:`models.sparse_reward` - the sparse-feedback baseline over stacks of 5 frames
- :mod:`models.data` - trajectory / sketch / label ``.npz`` files, splits, balanced sampler
- :mod:`models.checkpoint` - save / load with provenance (config, preset, data, code version)
- :mod:`models.presets` - ``tiny``, ``small``, ``paper``
- :mod:`models.train_dynamics`, :mod:`models.train_reward`, :mod:`models.train_sparse_reward`
  - training entry points (callback, TensorBoard, tqdm, checkpoint + resume, torchrun/DDP)
- :mod:`models.diagnostics` - rollout strips and videos, MSE vs horizon, reward checks
- :mod:`models.cli` - ``request3d models ...`` / ``python -m models ...``
"""

import os

# oneDNN keeps the CPU kernels it generates for each convolution shape in a cache of 1024
# by default. The MPC planner's shared-prefix batches change size at nearly every step, so
# a replan needs a few thousand (layer, batch size) kernels and the default cache evicted
# and regenerated them on every replan: `tiny` rollouts of one replan 3.4-3.9 s with the
# default against 2.7-2.8 s with room for them (docs/benchmarks.md, MPC). Read by oneDNN
# when it first creates a kernel, so this must run before any model computes; a value
# already in the environment wins.
os.environ.setdefault("ONEDNN_PRIMITIVE_CACHE_CAPACITY", "8192")
