# A hand-written three-agent world: no river, no enemy; the kiln needs all three agents in it
# together, and each agent gathers its own resource.
name: trio
grid: {width: 36, height: 36}
agents: 3
episode_length: 800
step_penalty: -0.01
agent_hp: 100
items: [peat, sand, ore, kiln, glassware, ingot, lamp]
spawn: {at: [0, 0], size: [36, 36]}
zones:
  bog:      {at: [2, 2],   size: [4, 4], display: Bog}
  dunes:    {at: [29, 2],  size: [4, 4], display: Dunes}
  pit:      {at: [2, 29],  size: [4, 4], display: Ore Pit}
  yard:     {at: [15, 15], size: [5, 5], display: Kiln Yard}
  bench:    {at: [29, 29], size: [4, 4], display: Bench}
subtasks:
  - {name: peat,      option: CUT_PEAT,     target: bog,   produces: peat,      reward: 2.0, agents: [0]}
  - {name: sand,      option: SCOOP_SAND,   target: dunes, produces: sand,      reward: 2.0, agents: [1]}
  - {name: ore,       option: PICK_ORE,     target: pit,   produces: ore,       reward: 2.0, agents: [2]}
  - {name: kiln,      option: BUILD_KILN,   target: yard,  produces: kiln,      reward: 4.0, agents: [0, 1, 2], requires: [peat, sand, ore], agents_required: 3}
  - {name: glassware, option: BLOW_GLASS,   target: yard,  produces: glassware, reward: 3.0, agents: [1],       requires: [kiln]}
  - {name: ingot,     option: SMELT_INGOT,  target: yard,  produces: ingot,     reward: 3.0, agents: [2],       requires: [kiln]}
  - {name: lamp,      option: ASSEMBLE_LAMP, target: bench, produces: lamp,     reward: 15.0, agents: [0, 1, 2], requires: [glassware, ingot], terminal: true}
