"""dagcraft: cooperative multi-agent RL directed by a language-model commander.

Shared code lives here (world spec, configuration, CLI); the simulator, learner, commander and
monitor are under ``dagcraft.services`` (folder ``services/``), the message schemas under
``dagcraft.proto`` (folder ``proto/``).
"""

__version__ = "0.1.0"
