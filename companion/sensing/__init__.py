"""The field radar: its scans in the paper's frame (transform), per step (field_radar), on the wire (sapient)."""
