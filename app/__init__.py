"""vlmpose viewer: a viser web app that watches and steers the loop."""
