"""Studies built on the simulator: the speed/accuracy trade-off (tradeoff), the stability map
(stability) and the cost model of the physics a scene switches on (model_cost)."""
