"""DEM app: scenes of spheres, facets, walls and periodic cells behind the mupif_lite Application API."""
