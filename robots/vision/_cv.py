"""OpenCV for the camera-side methods, or one clear error naming the extra to install (internal)."""

from ultrasound.errors import MissingExtraError

try:
    import cv2
except ImportError as exc:  # pragma: no cover - exercised in a subprocess without cv2 (tests/test_extras.py)
    raise MissingExtraError(
        f"this needs OpenCV ({exc.msg}): pip install 'rhinous[vision]' (opencv-python-headless)") from None

__all__ = ["cv2"]
