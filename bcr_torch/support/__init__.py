"""Helpers shared by the control side and the inference backends, in one public place:
registries (:mod:`.registry`), names imported on first use (:mod:`.lazy`), argument checks
that name the argument (:mod:`.checks`) and the build and cache of the compiled kernels
(:mod:`.cpp_build`). They import nothing of the project but :mod:`bcr_torch.errors`."""
