"""Helpers for tests, benchmarks and examples: small scenes and direct probes of the renderer.

Not part of the layered library: no library module imports it (the layering test checks).
"""
