"""Motion-capture domain code over numpy/scipy: marker sets, gap filling, filtering."""
