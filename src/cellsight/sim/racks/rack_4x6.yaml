name: rack_4x6
rows: 4                 # short side
cols: 6                 # long side
pitch_mm: [22.0, 22.0]  # centre-to-centre along cols (x) and along rows (y)
slot_diameter_mm: 17.5
top_height_mm: 50.0     # top-plate surface above the table
size_mm: [146.0, 102.0, 54.0]   # length (along cols), width (along rows), height
