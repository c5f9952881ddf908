"""Synthetic data for the sample corpus and benchmarks: the actor, its speech, the shipped
characters' meshes. Nothing at run time depends on it except ``sample`` and the sample corpus."""
