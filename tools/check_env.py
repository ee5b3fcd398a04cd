"""Set-up check: the heavy imports work and exactly one OpenCV build owns cv2/."""
from importlib import metadata

import cv2
import mediapipe
import open3d
import torch

headless = metadata.distribution("opencv-contrib-python-headless")
owned = [f for f in (metadata.distribution("opencv-contrib-python").files or []) if str(f).startswith("cv2/")]
if owned:
    raise SystemExit("opencv-contrib-python (GUI build) is installed for real next to the headless build; remove it")
print(f"environment ok: torch {torch.__version__}, open3d {open3d.__version__}, mediapipe {mediapipe.__version__}, "
      f"opencv {cv2.__version__} (headless {headless.version})")
