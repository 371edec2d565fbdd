"""Physical constants, SI units, stated once for the whole project."""

#: Speed of light in vacuum [m/s]
SPEED_OF_LIGHT_M_PER_S = 299_792_458.0
#: Boltzmann constant [J/K]
BOLTZMANN_J_PER_K = 1.380649e-23
#: Reference noise temperature for noise figures [K]
REFERENCE_TEMPERATURE_K = 290.0
#: Vacuum permittivity [F/m]
VACUUM_PERMITTIVITY_F_PER_M = 8.8541878128e-12
