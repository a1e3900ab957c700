# The default world: the crafting grid-world of the thesis (chapter 4, Tables 2 and 4).
#
# Coordinates are cells: x grows to the right (0..width-1), y grows downwards (0..height-1).
# A rectangle is `at: [x, y]` (its top-left cell) and `size: [w, h]`.
# The DAG is not written anywhere as code: it follows from each subtask's `requires`/`produces`.
name: thesis
grid: {width: 60, height: 60}
agents: 2
episode_length: 800          # steps; truncation after this many
step_penalty: -0.01          # shared reward added every step
agent_hp: 100                # an agent at 0 HP ends the episode ("game over")

# Inventory items, shared by the team. Each is a 0/1 flag (an item is had or not; a milestone
# pays once per episode). The thesis's inventory vector has 10 slots: the observation pads the
# 9 items below with zeros up to `observation.inventory_slots`.
items: [wood, stone, pickaxe, iron, sword, armor, bridge, enemy, gold]

# Where agents start: a uniformly random passable cell of this rectangle, every episode.
spawn: {at: [0, 0], size: [28, 60]}     # the near side of the river

# The river splits the map; its crossing opens once the item `opens_with` is had.
terrain:
  river: {at: [28, 0], size: [4, 60]}
  crossing: {at: [28, 28], size: [4, 4], opens_with: bridge}

# Zones: rectangles where subtasks happen. `display` is the name the commander sees
# (aliases / semantic shift rename displays only). Declaration order = target index (Table 4).
zones:
  wood:      {at: [3, 3],   size: [5, 5], display: Wood}       # the forest
  stone:     {at: [3, 52],  size: [5, 5], display: Stone}      # the quarry
  workbench: {at: [12, 28], size: [4, 4], display: Workbench}
  iron:      {at: [18, 50], size: [5, 5], display: Iron}       # the iron vein
  bridge:    {at: [24, 28], size: [4, 4], display: Bridge}     # the bridge site
  gold:      {at: [55, 29], size: [2, 2], display: Gold}       # the gold spawn tile(s)

# The enemy lives on the far side. `dynamic` chases any agent that crossed into its territory
# (moving one cell every `move_every` steps); `static` stays at home. It hits adjacent agents.
enemy:
  display: Enemy
  hp: 100
  damage_solo: 10            # HP removed per step by one attacking agent
  damage_both: 50            # HP removed per step when both agents attack in the same step
  mode: dynamic
  home: [46, 30]
  territory: {at: [32, 0], size: [28, 60]}
  move_every: 2
  attack: 4                  # HP an adjacent enemy removes from an agent per step
  armor_item: armor          # having this item scales the enemy's attack by armor_factor
  armor_factor: 0.5
  reach: 1                   # Chebyshev distance at which agents and enemy can hit each other

# Subtasks (Table 2 rewards, Table 4 options). `target` is a zone or `enemy`. `agents` lists the
# agent(s) responsible for the option (Table 4), `agents_required` how many must stand in the
# zone when one of them interacts. The option of a subtask succeeds when its item is gained.
subtasks:
  - {name: wood,    option: COLLECT_WOOD,  target: wood,      produces: wood,    reward: 2.0, agents: [0]}
  - {name: stone,   option: COLLECT_STONE, target: stone,     produces: stone,   reward: 2.0, agents: [1]}
  - {name: pickaxe, option: CRAFT_PICKAXE, target: workbench, produces: pickaxe, reward: 3.0, agents: [0, 1], requires: [wood, stone]}
  - {name: iron,    option: MINE_IRON,     target: iron,      produces: iron,    reward: 2.0, agents: [1],    requires: [pickaxe]}
  - {name: sword,   option: CRAFT_SWORD,   target: workbench, produces: sword,   reward: 3.0, agents: [0, 1], requires: [iron]}
  - {name: armor,   option: CRAFT_ARMOR,   target: workbench, produces: armor,   reward: 3.0, agents: [0, 1], requires: [iron]}
  - {name: bridge,  option: BUILD_BRIDGE,  target: bridge,    produces: bridge,  reward: 3.0, agents: [0, 1], requires: [wood], agents_required: 2}
  - {name: enemy,   option: FIGHT_ENEMY,   target: enemy,     produces: enemy,   reward: 10.0, agents: [0, 1], requires: [bridge, sword, armor]}
  - {name: gold,    option: COLLECT_GOLD,  target: gold,      produces: gold,    reward: 15.0, agents: [1],   requires: [enemy], terminal: true}

# The Meta-Controller's options: one per subtask (above) plus this idle option.
idle_option: IDLE
initial_options: [COLLECT_WOOD, COLLECT_STONE]   # per agent, at every reset (thesis 6.7.1)

observation:
  inventory_slots: 10        # the thesis's 10-slot inventory vector
  normalize_positions: true  # x/(width-1), y/(height-1); false gives raw cells as in eq. 27

shaping:
  d_max: 85.0                # Phi = d_max - distance; ~ the grid diagonal
