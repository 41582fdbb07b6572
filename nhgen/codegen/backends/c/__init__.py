"""C backend for the LEGO NXT (ARM7TDMI, no FPU): float only, own elementary functions."""
from .c_config import CConfig
from .render import common_files, default_config, model_files, render
from .. import Backend

BACKEND = Backend("c", "c", default_config, render, common_files=common_files, model_files=model_files, order=2)

__all__ = ["BACKEND", "CConfig", "common_files", "default_config", "model_files", "render"]
