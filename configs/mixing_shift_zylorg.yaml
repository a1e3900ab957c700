# Semantic shift (thesis 7.4.3): at update 500 the Workbench is renamed "Zylorg" in the commander's
# prompt space only (nothing in the world changes). Meaningful with an LLM commander (the
# scripted hierarchy ignores names); set commander.backend to an LLM backend once one exists.
name: mixing_shift_zylorg
mode: mixing
enemy_mode: static
total_steps: 20000000
commander:
  backend: scripted
shift:
  at_update: 500
  aliases: {workbench: Zylorg}
