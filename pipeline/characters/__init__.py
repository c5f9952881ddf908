"""Characters: manifests (loading, checking, placing on a mesh) and the RBF map."""
