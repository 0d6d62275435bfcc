"""Refinement orchestration: crops, renders, the inner/outer loops and the public Refiner.

* :mod:`.refiner` - ``cir.Refiner`` (``flow="dis"`` or ``from_pretrained``) and its output;
* :mod:`.loop` - the coupled loop for all objects of an image (``refine_objects``);
* :mod:`.estimator` - the seam to correspondence proposers: :mod:`.dis` (OpenCV DIS flow),
  :mod:`.oracle` (ground truth, for tests), ``cir.model.NetworkEstimator`` (learned);
* :mod:`.views` (render poses, renders, the 1/4 grid), :mod:`.induced` (pose-induced correspondences);
* :mod:`.presets` (``RefineConfig``, ``fast`` / ``default`` / ``accurate``), :mod:`.validate` (input checks),
  :mod:`.noise` (the paper's pose perturbation);
* command line: :mod:`.cli_refine` (``cir refine``), :mod:`.viz` (``cir viz``); ``cir demo`` is :mod:`cir.demo`, above refine and estimate.
"""
