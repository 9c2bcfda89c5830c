"""The physical plant: the FE reflector model, Newmark integration, amplifier
saturation, DIC measurement, and the plant process (docs/design.md section 3)."""
