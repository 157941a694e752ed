"""The bundled sample scenes (``kitchen.glb``, ...), installed as the data-only package ``vlmpose_samples``.

Made by ``scripts/build_sample_scenes.py``; found through :func:`vlmpose_core.scene.io.sample_scene_path`,
so a pip-installed vlmpose (a Ray worker node, say) has them too, not only a source checkout.
"""
