"""Synthetic data with exact truth: flows, beamlets, tags, rendering, the imaging chain, camera and presets."""
