"""coopcruise: cooperative cruise control by distributed Nash-bargaining MPC.

The package is laid out by what runs where: `coopcruise.plant` (dynamics and the plant
node), `coopcruise.agents` (controllers and the agent node), `coopcruise.bus` (messages,
topics, transports, the network model, the recorder), `coopcruise.scenarios` (schema and
presets) and `coopcruise.tools` (the command line, metrics, plots, benchmarks).
"""

__version__ = "0.1.0"
