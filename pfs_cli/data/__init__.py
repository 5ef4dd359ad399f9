"""Training-data synthesis: mesh corpora, procedural shapes, backgrounds, the sample cache, the Dataset.

Modules (import them directly; this package imports nothing heavy):

* :mod:`.corpora`: Sweet Home 3D / pybullet_data / procedural / user-folder corpora, manifests, splits.
* :mod:`.procedural`: random compositions of primitives with random textures.
* :mod:`.backgrounds`: procedural backgrounds and textures, pybullet_data images.
* :mod:`.cache`: the per-mesh sample cache (grey view grid + query renders), built by spawn workers.
* :mod:`.dataset`: a torch Dataset composing training samples on the fly from the cache.
"""
