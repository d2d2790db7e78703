"""`hilq console`: a person as the expert, answering the agent's queries in a browser."""
