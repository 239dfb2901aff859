"""Teaching by example: difference surfaces, component learning, morphing, templates."""
