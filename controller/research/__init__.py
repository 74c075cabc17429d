"""Offline only (free to import torch): evaluation, protocols, training."""
