"""cir.data: object models, BOP datasets, results files, synthetic data and crops.

Modules (imported on use, so ``import cir.data`` stays light):

* :mod:`cir.data.objects` -- ``load_objects(models_dir)``, ``load_object(path)``,
  ``make_object(mesh)``: meshes in metres with diameter, bbox, surface points, symmetries.
* :mod:`cir.data.bop` -- ``BopDataset(root, split)`` (lazy per-image / per-instance
  iteration), ``BopWriter``, ``read_results`` / ``write_results``.
* :mod:`cir.data.synth` -- ``generate(out, ...)``, the ``cir synth`` command.
* :mod:`cir.data.procedural` -- ``procedural_objects(count, seed, variety)``; :mod:`cir.data.parts`
  -- plates, rings, cups and tools of the rich variety.
* :mod:`cir.data.perturb` -- the paper's pose perturbation, ``perturbed_ground_truth(dataset)``.
* :mod:`cir.data.detections` -- ``Detection`` and the BOP default-detections JSON;
  :mod:`cir.data.noisy_detections` -- noisy detections from the ground truth.
* :mod:`cir.data.sensor` -- ``sensor_depth(depth, rng)``: sensor-like depth noise.
* :mod:`cir.data.crops` -- ``crop_inputs``, ``crop_boxes``, ``crop_intrinsics``,
  ``translation_from_box``, ``mask_to_box``.
"""
