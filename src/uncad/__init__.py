"""uncad: uncertainty-aware end-to-end driving planning (an implementation of UncAD).

Data flows one way: importer -> Scene -> Sample(Inputs, Targets) -> encoder -> MUE -> UGPnP
-> UCAS -> metrics. See README.md for the architecture map.
"""

__version__ = "0.1.0"
