"""Files in and out: recorded logs, result.json, URDF."""
