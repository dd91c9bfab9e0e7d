"""AFRG hybrid force/position controller, job runner and safety.

Core (no Zenoh): :class:`afrg_controller.controller.Controller` (phases, jobs, safety) around
:class:`afrg_controller.law.HybridLaw`; :mod:`afrg_controller.harness` runs it in-process against
a cell. Service: ``afrg controller`` (:mod:`afrg_controller.service`); client: ``afrg grind``
(:mod:`afrg_controller.grind`). See docs/controller.md.
"""
