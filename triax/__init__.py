"""triax: IMU attitude estimators side by side, scored against ground truth."""

__version__ = "0.1.0"
