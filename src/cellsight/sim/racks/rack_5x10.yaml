name: rack_5x10
rows: 5                 # short side
cols: 10                # long side
pitch_mm: [20.5, 21.0]  # centre-to-centre along cols (x) and along rows (y)
slot_diameter_mm: 17.0
top_height_mm: 52.0     # top-plate surface above the table
size_mm: [222.0, 118.0, 56.0]   # length (along cols), width (along rows), height
