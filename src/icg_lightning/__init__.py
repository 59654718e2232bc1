"""icg-lightning: intra-view and cross-view geometric knowledge for stereo matching (ICGNet)."""

__version__ = "0.1.0"
