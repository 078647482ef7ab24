"""The simulator: scenes, the pybullet world, the gymnasium env, its
vehicle parameters and observation contract, and the policies that need
no learning."""
