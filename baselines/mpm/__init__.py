"""MLS-MPM in Taichi and the two MPM baselines (PhysGaussian, DiffMPM).

Import the methods lazily so ``import baselines.mpm`` does not initialise Taichi.
"""


def __getattr__(name):
    if name == "PhysGaussianMethod":
        from baselines.mpm.physgaussian import PhysGaussianMethod

        return PhysGaussianMethod
    if name == "DiffMPMMethod":
        from baselines.mpm.diffmpm import DiffMPMMethod

        return DiffMPMMethod
    raise AttributeError(name)
