"""Scenes: the object model (``model``), what names a scene to load (``spec``: :class:`SceneSpec`), reading and
writing files (``io/``: glTF, OBJ/PLY, export; ``files``: writing any file whole), RGB-D captures lifted to
point-cloud objects (``rgbd/``), materials and colours (``visuals``), and the procedural object library behind
the sample scenes and the task suite (``assets``).
"""
