"""Offline builders: workstation simulator, recording, clustering, mask and pack writing."""

import os

# rMuscle never downloads at run time: keep the Hugging Face libraries from trying the hub.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
