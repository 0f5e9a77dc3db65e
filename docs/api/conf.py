"""Sphinx configuration of koopfast's API reference (`make docs`): autodoc reads the numpydoc
docstrings of the built package through napoleon; warnings are errors (`-W` in the Makefile)."""

project = "koopfast"
extensions = ["sphinx.ext.autodoc", "sphinx.ext.napoleon"]
napoleon_google_docstring = False
napoleon_numpy_docstring = True
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"members": True, "undoc-members": False, "show-inheritance": False}
exclude_patterns = ["_build"]
html_theme = "alabaster"
# Attributes sections as fields of their class, not second descriptions of its properties.
napoleon_use_ivar = True
# A size named in a type (`n_states`) matches the attribute of every class that has one: not an error.
suppress_warnings = ["ref.python"]
