name: rack_8x12
rows: 8                 # short side
cols: 12                # long side
pitch_mm: [20.0, 20.5]  # centre-to-centre along cols (x) and along rows (y)
slot_diameter_mm: 17.0
top_height_mm: 55.0     # top-plate surface above the table
size_mm: [254.0, 178.0, 59.0]   # length (along cols), width (along rows), height
