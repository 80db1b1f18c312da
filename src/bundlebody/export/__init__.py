"""Exports of a fitted clip (``fits.npz``) for other tools: BVH, glTF 2.0 / GLB, npz (project copy and
SMPL-style), CSV.

Modules: ``root_motion`` (the root translation recovered from the weak-perspective camera, and the
world axes of exported files), ``skeleton`` (the optimised skeleton, its per-frame motion in a world
and the folded skinning weights), ``api`` (reading and checking a fits file for export, choosing
output paths, the one entry point ``export_fits`` the CLI calls), ``bvh``, ``gltf``, ``tables``
(CSV and npz writers). Every file is written atomically (``bundlebody.io.atomic``).
"""
