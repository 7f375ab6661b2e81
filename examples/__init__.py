"""Runnable examples, one per workflow (``python examples/<name>.py --out DIR``; see each file's docstring).

A package only so that ``examples.adding_a_scene:BoxDropScene`` can be imported by name (``SceneEntry.scene``)
when the examples are imported from the repository root, as ``tests/test_examples.py`` does.
"""
