"""Suite-wide pytest configuration: this folder is on ``sys.path`` (pytest puts a root
conftest's folder there), so shared helpers such as ``fuzzing`` import by name."""
