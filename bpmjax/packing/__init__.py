"""Specimen generation: seed expansion packing, boundaries, bonding, specimen files."""
from .sdf import (SDF, Box, Column, Cylinder, Difference, Intersection, Layered, borehole,
                  layer_index, make_boundary)
from bpmjax.packing.sem import SEMPacking, sem_pack, tangent_centres, wall_tangent_centres
from bpmjax.packing.specimen import Specimen, SpecimenError, pack, read_specimen, write_specimen

__all__ = [
    "SDF", "Box", "Column", "Cylinder", "Difference", "Intersection", "Layered", "borehole",
    "layer_index", "make_boundary",
    "SEMPacking", "sem_pack", "tangent_centres", "wall_tangent_centres",
    "Specimen", "SpecimenError", "pack", "read_specimen", "write_specimen",
]
