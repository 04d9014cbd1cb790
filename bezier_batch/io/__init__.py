"""Readers and writers: landmarks in, EXR maps, meshes, previews and the manifest out.

Depends on ``bezier_batch.config`` only; every writer is atomic (see ``atomic``).
"""
