name: tapjump
display_name: tapjump
contributions:
  commands:
    - id: tapjump.get_reader
      python_name: tapjump.analysis.napari_plugin:get_reader
      title: Open a tapjump folder (tracked output, rendered sequence, simulation run)
    - id: tapjump.jump_widget
      python_name: tapjump.analysis.napari_plugin:JumpWidget
      title: Jumps of a tapjump folder
  readers:
    - command: tapjump.get_reader
      filename_patterns: ["*"]
      accepts_directories: true
  widgets:
    - command: tapjump.jump_widget
      display_name: Jumps
