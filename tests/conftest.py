import os

# Rerun's analytics stay off in every test; nothing reaches the internet.
os.environ.setdefault("CI", "1")
os.environ.setdefault("RERUN_ANALYTICS", "0")
