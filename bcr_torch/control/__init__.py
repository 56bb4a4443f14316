"""Control maths: the batched Riccati and Stein solvers, the cost of a gain, posterior gains."""
