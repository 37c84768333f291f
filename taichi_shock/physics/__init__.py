"""The model's physics: units, shock relations, contact law, gas forces, the coupled gas."""
