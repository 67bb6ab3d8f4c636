"""Choices shared by several commands (typer needs Enums for them)."""

from enum import Enum


class Preset(str, Enum):
    fast = "fast"
    default = "default"
    slow = "slow"
