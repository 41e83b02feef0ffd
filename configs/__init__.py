"""Training configurations: Python files whose ``get_config()`` returns a ConfigDict.

``common.py`` holds every field with its default (a short CPU run of the
largest range on synthetic scenes); the other files override only what
differs. Each file's docstring gives its command line.
"""
