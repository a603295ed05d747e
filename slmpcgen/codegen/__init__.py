"""C code generation: C printing of the model, real types, the emission of a controller folder."""
