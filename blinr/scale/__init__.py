"""Scale-out: many scenes per command on local worker processes or a Ray cluster (docs/scale.md)."""
