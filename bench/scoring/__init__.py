"""The engine's scoring, never seen by a method: evaluation, normalisation, quality, profiles, velocity, features,
agreement between methods and time to quality."""
