"""2D face landmark detectors and the MediaPipe -> iBUG-68 mapping."""
