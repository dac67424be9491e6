"""Bridges from attnops to other libraries, one submodule each.

A submodule imports its library when it is imported itself, never before: ``import attnops``
imports none of them (``attnops.integrations.transformers`` needs the ``transformers`` extra).
"""
