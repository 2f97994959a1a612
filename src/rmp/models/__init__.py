"""Backbones (plain ``nn.Module``s that know nothing about Lightning or files) and their registry."""

from rmp.models.autobot import AutoBot, AutoBotEgo, AutoBotJoint
from rmp.models.registry import create_model, list_models, register_model

__all__ = ["AutoBot", "AutoBotEgo", "AutoBotJoint", "create_model", "list_models", "register_model"]
