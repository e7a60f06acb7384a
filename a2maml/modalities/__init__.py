"""The sensor modalities as registered units (a2maml/modalities/base.py): ``MODALITY_UNITS[name]``.

A new modality is one module here that registers its ``Modality`` (import it below), its name in
``contract.MODALITIES`` and one yaml per backbone in ``conf/encoder/<name>/``.
"""
from .base import MODALITY_UNITS, Modality, Raw, modality, register_modality
from . import rgb, lidar  # noqa: E402,F401  (each registers its unit)

__all__ = ["MODALITY_UNITS", "Modality", "Raw", "modality", "register_modality"]
