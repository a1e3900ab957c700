# A hand-written world a new user might bring: the thesis's kind of task with every name
# changed, another grid and river, one more DAG layer (the banner), the agents' roles swapped.
name: relay
grid: {width: 72, height: 56}
agents: 2
episode_length: 800
step_penalty: -0.01
agent_hp: 100
items: [timber, granite, drill, copper, blade, shield, banner, span, beast, chalice]
spawn: {at: [0, 0], size: [38, 56]}
terrain:
  river: {at: [38, 0], size: [3, 56]}
  crossing: {at: [38, 12], size: [3, 4], opens_with: span}
zones:
  grove:  {at: [4, 44],  size: [5, 5], display: Grove}
  quarry: {at: [28, 4],  size: [5, 5], display: Quarry}
  lathe:  {at: [16, 24], size: [4, 4], display: Lathe}
  vein:   {at: [4, 6],   size: [5, 5], display: Copper Vein}
  jetty:  {at: [33, 12], size: [4, 4], display: Jetty}
  vault:  {at: [66, 48], size: [2, 2], display: Vault}
enemy:
  display: Beast
  hp: 100
  damage_solo: 10
  damage_both: 50
  mode: dynamic
  home: [58, 30]
  territory: {at: [41, 0], size: [31, 56]}
  move_every: 2
  attack: 4
  armor_item: shield
  armor_factor: 0.5
  reach: 1
subtasks:
  - {name: timber,  option: FELL_TIMBER,    target: grove,  produces: timber,  reward: 2.0, agents: [1]}
  - {name: granite, option: CUT_GRANITE,    target: quarry, produces: granite, reward: 2.0, agents: [0]}
  - {name: drill,   option: TURN_DRILL,     target: lathe,  produces: drill,   reward: 3.0, agents: [0, 1], requires: [timber, granite]}
  - {name: copper,  option: DIG_COPPER,     target: vein,   produces: copper,  reward: 2.0, agents: [0],    requires: [drill]}
  - {name: blade,   option: TURN_BLADE,     target: lathe,  produces: blade,   reward: 3.0, agents: [0, 1], requires: [copper]}
  - {name: shield,  option: TURN_SHIELD,    target: lathe,  produces: shield,  reward: 3.0, agents: [0, 1], requires: [copper]}
  - {name: banner,  option: SEW_BANNER,     target: lathe,  produces: banner,  reward: 4.0, agents: [0, 1], requires: [blade, shield]}
  - {name: span,    option: LAY_SPAN,       target: jetty,  produces: span,    reward: 3.0, agents: [0, 1], requires: [timber], agents_required: 2}
  - {name: beast,   option: SLAY_BEAST,     target: enemy,  produces: beast,   reward: 10.0, agents: [0, 1], requires: [span, banner]}
  - {name: chalice, option: LIFT_CHALICE,   target: vault,  produces: chalice, reward: 15.0, agents: [0],   requires: [beast], terminal: true}
idle_option: WAIT
observation: {inventory_slots: 10, normalize_positions: true}
shaping: {distance: path}     # moves around the river, not the straight line (docs/worlds.md)
