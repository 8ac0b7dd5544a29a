"""Networks of CoDEPS: ResNet encoders, the depth, semantic, instance and pose heads, their composition."""
