"""Activation-steering self-guidance for transformer VLAs (OpenVLA-OFT style) through forward hooks.

Importing this package needs only torch; the reference VLA (:mod:`sgac_vla.hooks.reference_vla`) imports
transformers and is not imported here.
"""

from sgac_vla.hooks.blocks import BLOCK_PATHS, BlockStack, find_blocks, resolve_blocks, select_layers
from sgac_vla.hooks.current_past import current_half, split_halves, stack_current_past
from sgac_vla.hooks.positions import TokenPositions
from sgac_vla.hooks.steering import MODES, ActivationSteeringHandle, apply_activation_steering
from sgac_vla.hooks.taps import DEFAULT_TAPS, TAP_KINDS, default_tap, install_tap

__all__ = [
    "BLOCK_PATHS",
    "DEFAULT_TAPS",
    "MODES",
    "TAP_KINDS",
    "ActivationSteeringHandle",
    "BlockStack",
    "TokenPositions",
    "apply_activation_steering",
    "current_half",
    "default_tap",
    "find_blocks",
    "install_tap",
    "resolve_blocks",
    "select_layers",
    "split_halves",
    "stack_current_past",
]
