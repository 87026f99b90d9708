"""Request and response schemas, one module per resource (Create / Public / List families)."""
