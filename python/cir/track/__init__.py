"""cir.track: 6D poses through a video from one registration, with losses noticed and recovered.

* :mod:`cir.track.tracker` -- ``Tracker`` (``start``, ``update``, ``reacquire``) and ``TrackState``;
* :mod:`cir.track.evidence` -- whether an object is where its pose says (in view, depth agreement).
"""
from .tracker import DIS_TRACK_SCHEDULE, RGB_TRACK_SCHEDULE, TRACK_SCHEDULE, Tracker, TrackState, default_schedule

__all__ = ["Tracker", "TrackState", "TRACK_SCHEDULE", "RGB_TRACK_SCHEDULE", "DIS_TRACK_SCHEDULE", "default_schedule"]
