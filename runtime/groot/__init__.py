"""GR00T N1.6 (Isaac-GR00T's `Gr00tN1d6`), natively: so far its action head (config, model). Not yet a family:
the Eagle backbone, checkpoint loading, preprocessing, caches and the registry line are still to come.
"""
