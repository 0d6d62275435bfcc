"""Refinement: the public Refiner, its schedules, and the coupled loop it runs.

* :mod:`.refiner` - ``cir.Refiner`` (``model="dis"``, a shipped model or a checkpoint) and its output;
* :mod:`.estimators` - the registry of correspondence estimators and ``resolve_model``, which gives
  each mode (RGB-D, RGB) its estimator and schedule; :mod:`.dis` (OpenCV DIS flow);
  ``cir.model.NetworkEstimator`` (learned); ``cir.testing.OracleEstimator`` (ground truth, for tests);
* :mod:`.presets` (``RefineConfig``, ``Schedule``, ``fast`` / ``default`` / ``accurate`` / ``authors``),
  :mod:`.shipped` (the shipped models' schedules), :mod:`.validate` (input checks, ``check_image``);
* :mod:`.loop` - the outer and inner loops for all objects of an image (``refine_objects``);
  :mod:`.step` - the shared refinement step (pairs, begin, inner step; training runs it too);
  :mod:`.views` (render poses, renders, the 1/4 grid), :mod:`.induced` (pose-induced correspondences);
* command line: :mod:`.cli_refine` (``cir refine``), :mod:`.viz` (``cir viz``); ``cir demo`` is
  :mod:`cir.demo`, above refine and estimate.
"""
