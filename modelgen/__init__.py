"""Model generation: spacecraft description -> CasADi equations -> compiled C."""
