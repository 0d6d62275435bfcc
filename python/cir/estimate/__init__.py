"""cir.estimate: from detections to 6D poses, with no initial pose.

The paper's first two stages in front of the refiner:

* :mod:`cir.data.detections` (re-exported as ``cir.data.detections``) -- ``Detection``,
  ``read_detections`` (the BOP default-detections JSON, both COCO RLE forms), ``filter_detections``
  (targets, min score); :mod:`cir.data.noisy_detections` -- the detector stand-in of ``cir synth``.
* :mod:`cir.estimate.hypotheses` -- ``rotation_grid`` (a near-uniform SO(3) grid with a stated
  spacing), ``reduce_by_symmetry``, ``initial_translation``.
* :mod:`cir.estimate.scoring` -- ``HypothesisScorer``: every hypothesis of a detection scored at
  once by low-resolution render-and-compare (mask, depth and colour agreement).
* :mod:`cir.estimate.appearance` -- rendered against observed texture gradients at a pose.
* :mod:`cir.estimate.estimator` -- ``Estimator``: hypotheses -> scoring -> DIS refines the best k
  -> re-scoring -> the learned refiner refines the best -> final pick.
* :mod:`cir.estimate.cli_estimate` -- ``cir estimate``.
"""
