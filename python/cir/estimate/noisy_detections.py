"""The detector stand-in lives in :mod:`cir.data.noisy_detections`; re-exported here."""
from ..data.noisy_detections import noisy_detections, write_noisy_detections  # noqa: F401
