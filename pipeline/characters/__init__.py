"""Characters: the model and its manifests, regions, the mesh graph, placement, skinning, retargeting.

- :mod:`~pipeline.characters.model`: the :class:`~pipeline.characters.model.Character`;
- :mod:`~pipeline.characters.manifest`: reading, checking and writing character manifests;
- :mod:`~pipeline.characters.regions`: deformation regions (lips split along the slit, jaw, ...);
- :mod:`~pipeline.characters.meshgraph`: the mesh edge graph and surface distances;
- :mod:`~pipeline.characters.placement`: fitting the actor's face to any mesh;
- :mod:`~pipeline.characters.skinning`: weights, the rig, the deformation ``v_f = v_0 + W d_f``;
- :mod:`~pipeline.characters.rbf`: the multiquadric RBF map;
- :mod:`~pipeline.characters.retargeting`: a sentence clip mapped onto a character.

Everything here but ``manifest`` (which reads YAML and meshes) is numpy/scipy only.
"""
