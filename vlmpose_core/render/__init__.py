"""Headless rendering: ``renderer`` (the Renderer), ``gl`` (context, lock, projection), ``shaders``,
``buffers`` (GPU uploads), ``framing`` (orbit cameras around objects), ``overlay`` (axes, labels)."""
