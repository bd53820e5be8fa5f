# synth: a scene rendered by `transcamp synth --out DATA/synth` (7-Scenes layout, official split).
name: synth
format: 7scenes
root: synth
split: official
config: synth
recall:
  translation: 0.25
  rotation_deg: 5.0
  note: "0.25 m and 5 deg"
validation: {every: 8}
