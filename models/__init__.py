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
