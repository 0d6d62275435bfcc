"""cir.train: training the CIR network.

* :mod:`.losses` - geodesic pose loss, L1 flow loss, their RAFT-weighted sum (symmetry-aware);
* :mod:`.step` - one unrolled training step (:class:`TrainConfig`: 1 view, 10 inner, 3 GN steps);
* :mod:`.data` - samples of visible instances with the paper's perturbation, augmentation;
* :mod:`.schedule` - linear warm-up then step decay;
* :mod:`.trainer` - AdamW, clipping, checkpoints with optimiser state, resume, CSV log;
* :mod:`.cli` - ``cir train``.
"""
