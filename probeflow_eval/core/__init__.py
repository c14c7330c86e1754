"""The house's foundations, below every pipeline: the registry, errors, safe writes, strict JSON, worker processes,
progress, command lines.
"""
