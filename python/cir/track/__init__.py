"""cir.track: 6D poses through a video from one registration, with losses noticed and recovered.

* :mod:`cir.track.tracker` -- ``Tracker`` (``start``, ``update``, ``reacquire``) and ``TrackState``;
* :mod:`cir.track.evidence` -- whether an object is where its pose says (in view, depth agreement).
"""
from .tracker import TRACK_SCHEDULE, Tracker, TrackState

__all__ = ["Tracker", "TrackState", "TRACK_SCHEDULE"]
