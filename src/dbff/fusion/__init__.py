"""Future fusion: points -> BEV layers (mapping), sample planning and (input, label) pairs, serial and Ray generation."""
