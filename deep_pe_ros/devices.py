"""The one place a ``device`` setting (``auto`` | ``cpu`` | ``cuda[:N]``) becomes a torch device."""

from __future__ import annotations


def resolve_device(device: str = "auto"):
    """``auto`` (or empty) → CUDA when torch sees a GPU, else CPU; ``cuda`` without one is an error."""
    import torch

    if device in ("", "auto", None):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if str(device).startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"device: {device} requested but torch sees no CUDA device")
    return torch.device(device)
