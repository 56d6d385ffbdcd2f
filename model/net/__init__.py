"""The FFB6D network: ResNet34-PSPNet, RandLA-Net, the fusions and heads, and its configuration."""
