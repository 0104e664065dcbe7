"""codesign: local dissipative controllers, line passivity, global consensus gains and
communication topology, with certificates and an independent verification.

Main entry points::

    from codesign.pipeline import Designer, design      # design(scenario, "robust", "soft") -> Design
    from codesign.artifact import load_design, save_design, law_from_design
    from codesign.verify import verify                  # verify(design, scenario) -> (Verification, report)

See docs/theory.md (equations as implemented, errata) and docs/formulations.md.
"""
