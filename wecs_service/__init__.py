"""WECS controller service."""

from wecs_service.protocol import DBC_PATH

__all__ = ["DBC_PATH"]
