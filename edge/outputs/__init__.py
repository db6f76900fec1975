"""Outputs of the tree map: inventory.csv, inventory.geojson, report.json, the comparison of two
inventories (``edge replay --expect``) and the evaluation against a truth.csv (``edge evaluate``).
"""
