"""Detections for the estimator: they live in :mod:`cir.data.detections` (a data format, below
every layer that uses it, ``cir synth --detections`` included); re-exported here."""
from ..data.detections import (Detection, as_detections, by_image, decode_rle, encode_rle,  # noqa: F401
                               filter_detections, read_detections, rle_area, write_detections)
