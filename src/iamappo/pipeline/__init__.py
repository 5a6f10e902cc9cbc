"""``iamappo reproduce``: presets and the cached, resumable pipeline of every stage."""
