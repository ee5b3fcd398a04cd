"""2D face landmarks on renders: detectors and the MediaPipe -> iBUG-68 mapping."""
