"""The engine's vocabulary: geometry, optics, the problem a method gets, the truth, parameters, columns, files,
resources, and the plug-in contract with its registry. Imports nothing else of ``bench``."""
