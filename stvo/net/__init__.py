"""The STVO network: DROID-VO's base + Temporal Propagation Module + Spatial Activation Module.

See :mod:`stvo.net.stvonet` for the API used by the VO frontend and the trainer.
"""
from stvo.net.checkpoint import LoadReport, load_checkpoint, read_checkpoint, save_checkpoint
from stvo.net.corr import CorrPyramid, OnDemandCorr, coords_grid, corr_channels
from stvo.net.sam import SAMConfig, SpatialActivation, depth_to_sam_disp
from stvo.net.stvonet import Features, STVOConfig, STVONet, TrainOutput, UpdateOutput, motion_input
from stvo.net.tpm import MotionStates, TemporalPropagation, TPMConfig
from stvo.net.upsample import convex_upsample, upsample_disp

__all__ = [
    "CorrPyramid", "Features", "LoadReport", "MotionStates", "OnDemandCorr", "SAMConfig", "STVOConfig", "STVONet",
    "SpatialActivation", "TPMConfig", "TemporalPropagation", "TrainOutput", "UpdateOutput", "convex_upsample",
    "coords_grid", "corr_channels", "depth_to_sam_disp", "load_checkpoint", "motion_input", "read_checkpoint",
    "save_checkpoint", "upsample_disp",
]
