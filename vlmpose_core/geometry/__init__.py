"""Numbers without a scene: the world frame and its direction words (``frame``), the pose update
equations Eq. 4 and Eq. 5 and its inverse (``pose``), pinhole cameras (``camera``).

Poses are (4, 4) float64 object->world matrices in metres; degrees only at the prompt boundary.
"""
