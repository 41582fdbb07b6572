"""C backend for the LEGO NXT (ARM7TDMI, no FPU): float only, own elementary functions."""
from .c_config import CConfig
from .render import common_files, default_config, model_files, render

__all__ = ["CConfig", "common_files", "default_config", "model_files", "render"]
