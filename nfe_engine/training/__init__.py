"""Training of the shipped networks: the face parser Theta now; the generator stages later."""
