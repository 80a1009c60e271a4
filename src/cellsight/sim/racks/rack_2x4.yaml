name: rack_2x4
rows: 2                 # short side
cols: 4                 # long side
pitch_mm: [24.0, 24.0]  # centre-to-centre along cols (x) and along rows (y)
slot_diameter_mm: 18.0
top_height_mm: 48.0     # top-plate surface above the table
size_mm: [110.0, 62.0, 52.0]    # length (along cols), width (along rows), height
